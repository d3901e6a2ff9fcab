"""Articulated objects (doors, drawers, lids, faucets): where *and how* to act on them (issue 13, MAAL / Where2Act).

``partnet``  reads PartNet-Mobility object folders (``mobility.urdf``, ``textured_objs/``, ``semantics.txt``,
             ``meta.json``, ``result.json``) into plain dataclasses: links, joints with limits, part semantics.
             numpy only, like ``affviz.core``.
``sim``      executes one Where2Act primitive (pushing, pulling, ...) with a flying two-finger gripper in SAPIEN's
             CPU physics and says whether it succeeded, as a plain ``Interaction`` record. Only module that imports
             ``sapien``; import it explicitly (``import affviz.articulated.sim``), opening data never loads physics.
``dataset``  an articulated dataset (object folders + split.json) and an object's surface points at a joint state.
``record``   ``affviz simulate``: Where2Act's trial recipe, run in ``sim``, appended to
             ``D/<object_id>/interactions/<primitive>.jsonl``; resumable, ``--workers`` processes (imports ``sim``).
``actionability``  the per-point ground truth in [0, 1] drawn from the recorded trials, stored beside the object.
"""
from __future__ import annotations

from affviz.articulated.partnet import ArticulatedObject, Joint, Link, Shape, read_partnet

__all__ = ["ArticulatedObject", "Joint", "Link", "Shape", "read_partnet"]
