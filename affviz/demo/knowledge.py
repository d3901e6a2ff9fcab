"""The demo's knowledge texts: PIADv2's two texts for each (class, affordance) pair, written by hand.

GREAT and QueryMe read, beside the interaction image, a "human knowledge" text (the interaction attributes: 3 short
phrases on how the body meets the object) and an "object knowledge" text (the geometric attributes: one sentence on
the object's shape where the affordance lies). PIADv2 has one pair of texts per image, written by a VLM; the demo's
images are renders grouped by (class, affordance), so the texts are per pair, as specific as the demo's instances
allow (a class spans several: the "hat" class holds a hat, a cap and a helmet, so ``hat/open`` is the helmet's
visor). Each phrase names the parts :mod:`affviz.demo.specs` labels for that affordance. Phrases hold no commas: the
text encoders split the human text on ``,``.

:func:`write_knowledge_csv` writes them in the native format's ``knowledge`` csv (docs/native-format.md).
"""
from __future__ import annotations

import csv
from collections.abc import Iterable
from pathlib import Path

COLUMNS = ("class", "affordance", "human", "object")

# (class, affordance) -> ((3 interaction phrases), geometry sentence)
KNOWLEDGE: dict[tuple[str, str], tuple[tuple[str, str, str], str]] = {
    # --- mug: a handled vessel (coffee mug, beer glass, cup)
    ("mug", "grasp"): (("fingers hook through the handle", "thumb presses on top of the handle",
                        "wrist lifts the mug upright"),
                       "A mug has a cylindrical body with an open top and a curved handle attached to one side."),
    ("mug", "contain"): (("hand holds the mug upright", "liquid is poured into the opening",
                          "the cavity fills from the bottom"),
                         ("A mug has a hollow cylindrical body closed at the bottom whose inner cavity opens at the "
                          "circular top rim.")),
    ("mug", "wrap_grasp"): (("palm presses against the body", "fingers curl around the cylinder",
                             "hand encircles the mug below the rim"),
                            ("A mug has a rounded cylindrical outer wall that a hand can encircle between its base and "
                             "its rim.")),
    ("mug", "pour"): (("hand grips the handle", "wrist tilts the mug sideways", "liquid flows over the rim"),
                      ("A mug has a thin circular rim at the top of its cylindrical wall over which liquid runs when "
                       "the mug is tilted.")),
    # --- cup: a vessel without a handle (plastic cup, tumblers)
    ("cup", "contain"): (("hand holds the cup upright", "drink is poured through the open top",
                          "liquid fills the inner cavity"),
                         ("A cup has a hollow cylindrical or slightly tapered body with a closed base and an open "
                          "circular top.")),
    ("cup", "wrap_grasp"): (("palm presses against the side wall", "fingers wrap around the body",
                             "thumb closes the grip opposite the fingers"),
                            ("A cup has a smooth handleless side wall that tapers slightly toward the base and fits "
                             "inside a closed hand.")),
    ("cup", "pour"): (("hand wraps around the body", "wrist tips the cup forward", "liquid runs over the lip"),
                      "A cup has a round open mouth bounded by a thin rim at the top of its wall."),
    # --- bottle: wine, beer, yogurt and baby bottles
    ("bottle", "grasp"): (("fingers close around the neck", "thumb opposes the fingers", "arm lifts the bottle"),
                          ("A bottle has a tall cylindrical body that narrows into a slim neck ending in a small "
                           "capped mouth.")),
    ("bottle", "contain"): (("hand holds the bottle upright", "liquid enters through the narrow mouth",
                             "the body fills from the base up"),
                            ("A bottle has a hollow cylindrical body and neck enclosing a large volume that is reached "
                             "only through a small opening on top.")),
    ("bottle", "open"): (("fingers grip the cap", "wrist twists the cap counterclockwise",
                          "other hand steadies the body"),
                         ("A bottle has a small cap or stopper that sits on the top of its neck and seals the round "
                          "mouth.")),
    ("bottle", "wrap_grasp"): (("palm wraps around the body", "fingers curl around the cylinder",
                                "hand holds the bottle upright"),
                               ("A bottle has a wide cylindrical lower body with a smooth curved surface that fills a "
                                "closed hand.")),
    ("bottle", "pour"): (("hand grips the body", "wrist tilts the bottle downward", "liquid streams out of the mouth"),
                         ("A bottle has a narrow neck ending in a small circular mouth at its top through which the "
                          "liquid leaves.")),
    # --- knife: kitchen and table knives
    ("knife", "grasp"): (("fingers wrap around the handle", "thumb rests along the spine",
                          "wrist holds the blade level"),
                         "A knife has a long flat blade joined end to end with a thicker elongated handle."),
    ("knife", "cut"): (("hand grips the handle", "edge presses down on the food",
                        "arm draws the blade back and forth"),
                       ("A knife has a thin flat blade with a sharp straight edge along one side that narrows to a "
                        "point.")),
    ("knife", "stab"): (("fist clenches the handle", "tip points at the target", "arm thrusts the blade forward"),
                        "A knife has a blade that tapers along its length to a sharp pointed tip opposite the handle."),
    # --- chair: antique, office, dining and child chairs
    ("chair", "sit"): (("hips lower onto the seat", "thighs rest on the flat surface", "feet stay on the floor"),
                       "A chair has a flat horizontal seat raised on legs or a base at about knee height."),
    ("chair", "support"): (("back leans against the backrest", "arms rest on the armrests",
                            "body weight shifts backward"),
                           ("A chair has an upright backrest rising from the rear edge of the seat and on some chairs "
                            "an armrest on either side.")),
    ("chair", "move"): (("hands grip the backrest", "arms pull the chair backward", "legs slide across the floor"),
                        "A chair stands on four legs or a wheeled base below the seat whose ends touch the floor."),
    # --- door: interior and exterior doors
    ("door", "open"): (("hand grasps the handle", "wrist turns the lever downward",
                        "arm swings the door on its hinges"),
                       ("A door is a tall flat rectangular panel hinged along one vertical side with a handle near the "
                        "opposite edge.")),
    ("door", "push"): (("palm presses flat on the panel", "arm extends forward", "body leans into the door"),
                       "A door has a large flat vertical panel that swings about hinges along one side."),
    ("door", "pull"): (("fingers wrap around the handle", "wrist turns the lever",
                        "arm draws the door toward the body"),
                       "A door has a handle that protrudes from its flat panel near the free edge at waist height."),
    # --- storage furniture: cabinets and a dresser with drawers
    ("storagefurniture", "support"): (("hand sets an object on the top", "forearm rests on the surface",
                                       "items stand on the flat worktop"),
                                      ("A cabinet has a flat horizontal top covering its box-shaped body at waist "
                                       "height.")),
    ("storagefurniture", "open"): (("fingers hook behind the handle", "arm pulls the drawer outward",
                                    "drawer slides out of the frame"),
                                   ("A cabinet has a box-shaped body whose front is divided into drawers and doors "
                                    "fitted with small handles.")),
    ("storagefurniture", "push"): (("palm presses on the drawer front", "arm pushes forward",
                                    "drawer slides back into the cabinet"),
                                   ("A cabinet has flat vertical drawer and door fronts set flush in its rectangular "
                                    "frame.")),
    ("storagefurniture", "pull"): (("fingers grip the handle", "wrist stays straight",
                                    "arm draws the drawer toward the body"),
                                   ("A cabinet has small bar or knob handles mounted on the fronts of its drawers and "
                                    "doors.")),
    # --- laptop
    ("laptop", "open"): (("fingertips lift the lid edge", "thumb holds the base down",
                          "wrist rotates the screen upward"),
                         "A laptop has a thin flat lid hinged to a thin flat base along their shared back edge."),
    ("laptop", "display"): (("eyes look at the screen", "head faces the open lid", "hands rest on the base"),
                            "A laptop has a flat rectangular screen set into the inner face of its upright lid."),
    ("laptop", "press"): (("fingertips tap the keys", "wrists rest on the base", "hands hover over the keyboard"),
                          "A laptop has a flat keyboard of small square keys on the upper face of its base."),
    # --- microwave: a microwave and a small oven
    ("microwave", "contain"): (("hand places food inside", "dish slides into the cavity",
                                "door closes over the food"),
                               ("A microwave is a box with a hollow rectangular cooking cavity behind a hinged front "
                                "door.")),
    ("microwave", "open"): (("fingers grip the door handle", "arm pulls the door outward",
                             "door swings on its side hinge"),
                            ("A microwave has a flat front door with a window that is hinged along one vertical side "
                             "and has a handle on the other.")),
    ("microwave", "pull"): (("fingers wrap around the handle", "wrist stays level",
                             "arm draws the handle toward the body"),
                            "A microwave has a vertical bar handle at the free edge of its front door."),
    ("microwave", "press"): (("fingertip pushes a button", "hand hovers over the control panel",
                              "fingers turn the dial"),
                             "A microwave has a narrow control panel of buttons and knobs beside its door."),
    ("microwave", "display"): (("eyes read the digits", "head faces the control panel",
                                "user checks the remaining time"),
                               ("A microwave has a small rectangular digital display at the top of its control "
                                "panel.")),
    # --- faucet: garden tap, shower mixer, kitchen faucet
    ("faucet", "grasp"): (("fingers close around the handle", "thumb rests on the knob",
                           "hand holds the handle firmly"),
                          "A faucet has a small knob or lever handle on top of or beside its curved spout."),
    ("faucet", "open"): (("fingers grip the handle", "wrist turns the knob", "water starts to flow"),
                         "A faucet has a rotating knob or lever on its body that controls the valve inside."),
    ("faucet", "pour"): (("hand turns the handle", "water streams from the spout", "hands wait under the outlet"),
                         "A faucet has a curved spout that ends in a downward-facing outlet from which water runs."),
    # --- vase: two vases and a jar
    ("vase", "contain"): (("hand holds the vase upright", "water is poured through the neck",
                           "stems stand in the cavity"),
                          "A vase has a hollow rounded body that narrows toward an open top."),
    ("vase", "wrap_grasp"): (("palm rests against the curved body", "fingers wrap around the widest part",
                              "second hand supports the base"),
                             "A vase has a smooth curved outer wall that bulges outward and narrows toward its neck."),
    ("vase", "pour"): (("hands grip the body", "wrists tip the vase", "water runs over the lip"),
                       "A vase has a round open mouth with a thin rim at the top of its neck."),
    # --- bowl: plain bowls and one with a handle
    ("bowl", "grasp"): (("fingers hook through the handle", "thumb rests on the rim", "hand lifts the bowl"),
                        "A bowl has a wide rounded body with a small handle that sticks out below its rim."),
    ("bowl", "contain"): (("hand holds the bowl level", "food is placed in the hollow",
                           "the curved inside holds the contents"),
                          ("A bowl has a wide hemispherical hollow above a small flat base and a broad circular "
                           "opening.")),
    ("bowl", "wrap_grasp"): (("palms cup the outer wall", "fingers spread under the bowl", "thumbs rest on the rim"),
                             "A bowl has a curved outer wall that widens from a small base to a broad rim."),
    ("bowl", "pour"): (("hands hold both sides", "wrists tilt the bowl", "contents slide over the rim"),
                       "A bowl has a broad round rim at the top of its curved wall over which the contents slide."),
    # --- trash can: bins with and without lids
    ("trashcan", "contain"): (("hand drops rubbish inside", "waste falls through the opening",
                               "the bin fills from the bottom"),
                              ("A trash can is a hollow upright container with a closed bottom and an open top that a "
                               "lid may cover.")),
    ("trashcan", "open"): (("fingers lift the lid edge", "arm raises the lid upward", "lid swings back on its hinge"),
                           "A trash can has a lid resting on top of its upright body that covers the opening."),
    ("trashcan", "pour"): (("hands grip the rim", "arms tip the bin over", "rubbish slides out over the edge"),
                           ("A trash can has a round or rectangular rim around its top opening over which the contents "
                            "are emptied.")),
    # --- bag: handbag, suitcase, briefcase
    ("bag", "grasp"): (("fingers close around the handle", "palm takes the weight", "arm hangs beside the body"),
                       "A bag has a soft or rigid box-shaped body with a handle or strap attached to its top."),
    ("bag", "lift"): (("hand grips the handle", "arm pulls upward", "the bag leaves the ground"),
                      "A bag has a looped handle or strap above its body that bears its full weight when lifted."),
    ("bag", "contain"): (("hands place items inside", "objects rest in the compartment",
                          "the closed body holds the load"),
                         "A bag has a hollow body that encloses a compartment for belongings."),
    ("bag", "open"): (("fingers pull the zip or clasp", "thumb releases the lock", "hands part the opening"),
                      "A bag has a closure like a zip or a lock along the seam where its body opens."),
    # --- hat: a hat, a cap and a helmet
    ("hat", "grasp"): (("fingers pinch the brim", "thumb holds the upper side", "hand lifts the hat off"),
                       "A hat has a rounded crown and a flat brim or visor projecting outward from its lower edge."),
    ("hat", "wear"): (("head enters the opening", "crown rests on top of the head", "hands pull the hat down"),
                      "A hat has a hollow dome-shaped crown whose open underside fits around the top of a head."),
    ("hat", "open"): (("fingers push the visor edge", "visor pivots upward", "face is uncovered"),
                      "A helmet has a curved visor hinged at both sides of its rounded shell in front of the face."),
    # --- kettle: espresso kettle, teapot, coffee press
    ("kettle", "grasp"): (("fingers wrap around the handle", "thumb rests on top of the handle",
                           "wrist lifts the kettle"),
                          "A kettle has a rounded body with a curved handle on one side and a small knob on its lid."),
    ("kettle", "contain"): (("hand holds the kettle upright", "water is poured in through the top",
                             "liquid fills the body"),
                            "A kettle has a hollow rounded body with a closed base that holds liquid under its lid."),
    ("kettle", "open"): (("fingers pinch the lid knob", "hand lifts the lid", "the opening is uncovered"),
                         ("A kettle has a removable lid with a small knob that covers the round opening on top of its "
                          "body.")),
    ("kettle", "pour"): (("hand grips the handle", "wrist tilts the kettle forward", "liquid flows from the spout"),
                         "A kettle has a narrow spout that projects from its body opposite the handle."),
    # --- display: TVs and a computer monitor
    ("display", "display"): (("eyes look at the screen", "head faces the display", "body sits at a viewing distance"),
                             "A display has a large flat rectangular screen framed by a thin border."),
    ("display", "support"): (("hands set the display on its stand", "base rests flat on the table",
                              "stand holds the screen upright"),
                             ("A display has a stand with a flat base below its screen that holds it upright on a "
                              "table.")),
}


def _texts(cls: str, affordance: str) -> tuple[tuple[str, str, str], str]:
    if (cls, affordance) not in KNOWLEDGE:
        raise KeyError(f"no knowledge text for ({cls!r}, {affordance!r}): add it to affviz.demo.knowledge")
    return KNOWLEDGE[(cls, affordance)]


def knowledge(cls: str, affordance: str) -> dict[str, object]:
    """``{"human": [3 phrases], "object": sentence}`` of a demo pair; KeyError naming the pair when it has none."""
    human, sentence = _texts(cls, affordance)
    return {"human": list(human), "object": sentence}


def write_knowledge_csv(path: Path, pairs: Iterable[tuple[str, str]]) -> int:
    """Write the ``knowledge`` csv of ``pairs`` (in their order) to ``path``; return the number of rows.
    The human field is the 3 phrases joined by ", " (csv-quoted)."""
    rows = [(cls, aff, *_texts(cls, aff)) for cls, aff in pairs]   # every KeyError before the file is touched
    with Path(path).open("w", encoding="utf-8", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(COLUMNS)
        for cls, aff, human, sentence in rows:
            w.writerow([cls, aff, ", ".join(human), sentence])
    return len(rows)
