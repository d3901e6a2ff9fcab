"""The brush cursor, drawn by the page: a ring that follows the pointer over the ground-truth pane.

viser sends the server clicks and drags but no pointer moves, so a cursor drawn in the scene could only sit where
the last dab was. Instead the server tells the page, through an Html widget, where the GT pane is on screen and how
large the brush is there; a small script in the page moves a ring with the pointer and hides it elsewhere. The
Html widget sets ``innerHTML``, which does not run ``<script>``: the code runs from an image's ``onerror``. Only
numbers from the server are put into it.
"""
from __future__ import annotations

import json
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from affviz.core.editing import Camera, PointIndex

RING_ID = "affviz-brush-cursor"

# Installs one pointer listener per page (kept across updates); each update replaces the numbers it reads. The
# ring shows only while the pointer is over the 3D canvas (viser stacks its canvases, all the size of the view).
_SCRIPT = """(function(){var w=window,s=w.__affvizBrush=w.__affvizBrush||{};s.spec=SPEC;
var ring=document.getElementById('RING');
if(!ring){ring=document.createElement('div');ring.id='RING';ring.style.cssText='position:fixed;display:none;'+
'pointer-events:none;z-index:50;border:2px solid rgb(0,190,255);border-radius:50%;box-sizing:border-box';
document.body.appendChild(ring);}
s.place=function(x,y,c){var p=s.spec;if(!p||!c||c.tagName!=='CANVAS'){ring.style.display='none';return;}
var r=c.getBoundingClientRect(),u=(x-r.left)/r.width,v=(y-r.top)/r.height,b=p.box,m=0.02;
if(u<b[0]-m||u>b[2]+m||v<b[1]-m||v>b[3]+m){ring.style.display='none';return;}
var d=Math.max(4,2*p.radius*r.height);ring.style.width=ring.style.height=d+'px';
ring.style.left=(x-d/2)+'px';ring.style.top=(y-d/2)+'px';ring.style.display='block';};
if(!s.installed){s.installed=true;document.addEventListener('pointermove',function(e){s.last=[e.clientX,e.clientY,
e.target];s.place(e.clientX,e.clientY,e.target);},{passive:true,capture:true});}
if(s.last){s.place(s.last[0],s.last[1],s.last[2]);}else if(!s.spec){ring.style.display='none';}})()"""


def cursor_spec(index: PointIndex, camera: Camera, radius: float) -> dict | None:
    """What :func:`cursor_html` needs to draw a brush of ``radius`` (a fraction of the object's size) over the points
    of ``index`` seen by ``camera`` (in the points' frame): their screen box and the brush's radius on screen at
    their median depth, both as fractions of the canvas; None when no point is in front of the camera."""
    from affviz.core.editing import project

    uv, depth = project(index, camera)
    ok = depth > 0
    if not ok.any():
        return None
    lo, hi = np.nanmin(uv[ok], axis=0), np.nanmax(uv[ok], axis=0)
    z = float(np.median(depth[ok]))
    r = radius * index.size
    return {"box": (*lo, *hi), "radius": r / (2 * z * np.tan(camera.fov / 2))}


def cursor_html(spec: dict | None) -> str:
    """The Html widget's content: ``spec`` = ``{"box": (u0, v0, u1, v1), "radius": r}`` — the GT pane's screen
    box and the brush radius, both normalised (u by the canvas width, v and r by its height) — or None to hide the
    ring (not editing, or another tool than the brush)."""
    if spec is None:
        data = "null"
    else:
        box = [round(float(x), 4) for x in spec["box"]]
        data = json.dumps({"box": box, "radius": round(float(spec["radius"]), 4)})
    code = _SCRIPT.replace("SPEC", data).replace("RING", RING_ID)
    # An attribute in double quotes: the code uses single quotes only.
    assert '"' not in code.replace(data, "")
    return f'<img src="data:," alt="" style="display:none" onerror="{code.replace(chr(34), "&quot;")}">'
