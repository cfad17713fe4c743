"""A copy of CALVIN's language annotations (mees/calvin, calvin_models/conf/annotations/):
new_playtable.yaml (training paraphrases) and both published versions of new_playtable_validation.yaml.
Colour families are written once with {c} for red / blue / pink (the files repeat them per colour).
"""

COLORS = ("red", "blue", "pink")

_ROTATE = [
    "grasp the {c} block, then rotate it {d}", "grasp the {c} block, then turn it {d}",
    "grasp the {c} block and rotate it {d}", "grasp the {c} block and turn it {d}",
    "take the {c} block and rotate it {d}", "take the {c} block and turn it {d}",
    "rotate {d} the {c} block", "rotate the {c} block 90 degrees to the {d}", "rotate the {c} block to the {d}",
    "rotate the {c} block towards the {d}", "turn the {c} block {d}",
]
_PUSH = [
    "push the {c} block towards the {d}", "push {d} the {c} block", "push the {c} block to the {d}",
    "go push the {c} block to the {d}", "slide the {c} block towards the {d}", "slide {d} the {c} block",
    "slide the {c} block to the {d}", "sweep the {c} block to the {d}", "go slide the {c} block to the {d}",
]
_SLIDER = [
    "grasp the door handle, then slide the door to the {d}", "grasp the door handle, then move the door to the {d}",
    "grasp the door handle and slide the door to the {d}", "grasp the door handle and move the door to the {d}",
    "move the door all the way to the {d}", "slide the door all the way to the {d}", "move the door to the {d}",
    "slide the door to the {d}", "push the door to the {d}", "move the door to the {d} side",
    "slide the door to the {d} side", "push the door to the {d} side", "slide the door to the {d}, then let it go",
    "move the door all the way to the {d} and let go", "move the sliding door to the {d}",
    "push the sliding door to the {d}",
]
_DRAWER = [
    "grasp the drawer handle, then {v} it", "grasp the drawer handle and {v} it",
    "grasp the handle of the drawer, then {v} it", "grasp the handle of the drawer and {v} it", "{v} the drawer",
    "go {v} the drawer", "{p} the handle of the drawer", "{p} the drawer", "{v} the cabinet drawer",
]
_LIFT_TABLE = [
    "lift the {c} block from the table", "pick up the {c} block on the table", "pick up the {c} block from the table",
    "lift the {c} block", "pick up the {c} block", "lift the {c} block up",
    "grasp the {c} block on the table and lift it up", "grasp the {c} block and lift it up",
    "grasp the {c} block on the table, then lift it up", "grasp the {c} block, then lift it up",
]
_LIFT_SLIDER = [
    "pick up the {c} block from the shelf", "pick up the {c} block from the sliding cabinet",
    "pick up the {c} block in the sliding cabinet", "grasp the {c} block lying on the shelf",
    "grasp the {c} block lying in the cabinet", "grasp the {c} block lying in the sliding cabinet",
    "grasp the {c} block lying in the slider", "lift the {c} block lying on the shelf",
    "lift the {c} block lying in the cabinet", "lift the {c} block lying in the sliding cabinet",
    "lift the {c} block lying in the slider", "in the slider pick up the {c} block",
    "in the cabinet pick up the {c} block", "in the slider grasp the {c} block", "in the cabinet grasp the {c} block",
    "in the sliding cabinet grasp the {c} block", "lift the {c} block on the shelf",
]
_LIFT_DRAWER = [
    "grasp the {c} block from the drawer", "grasp the {c} block lying in the drawer", "grasp the {c} block in the drawer",
    "pick up the {c} block lying in the drawer", "pick up the {c} block from the drawer",
    "pick up the {c} block in the drawer", "go towards the {c} block in the drawer and pick it up",
    "go towards the {c} block in the drawer and grasp it", "go towards the {c} block in the drawer and lift it",
    "lift the {c} block in the drawer", "lift the {c} block lying in the drawer",
]
_PLACE_SLIDER = ["place in slider", "put it in the slider"] + [
    f"{v} the {o} in the {s}"
    for s in ("sliding cabinet", "cabinet", "slider")
    for v in ("place", "put")
    for o in ("block", "object", "grasped object")
]
_PLACE_DRAWER = [f"{v} the {o} in the drawer" for v in ("place", "put", "store") for o in ("block", "object", "grasped object")] + [
    "move to the drawer and place the object", "go towards the drawer and place the object",
    "move to the drawer, then place the object", "move to the drawer and store the object",
    "go towards the drawer and store the object", "move to the drawer, then store the object",
]
_LIGHTBULB = [
    "turn {s} the light bulb", "turn {s} the yellow light", "turn {s} the yellow lamp", "move {u} the switch",
    "push the switch {u}wards", "slide {u} the switch", "move the light switch to turn {s} the light bulb",
    "toggle the light switch to turn {s} the light bulb", "move the light switch to turn {s} the yellow light",
    "toggle the light switch to turn {s} the yellow light",
]
_LED = [f"turn {{s}} the {x}" for x in ("led light", "led", "led lamp", "green light", "green lamp")] + [
    f"{v} the button to turn {{s}} the {x}"
    for v in ("push down", "push", "toggle")
    for x in ("led light", "led", "green light")
]

TRAIN: dict[str, list[str]] = {}
for c in COLORS:
    for d in ("right", "left"):
        TRAIN[f"rotate_{c}_block_{d}"] = [t.format(c=c, d=d) for t in _ROTATE]
        TRAIN[f"push_{c}_block_{d}"] = [t.format(c=c, d=d) for t in _PUSH]
for d in ("left", "right"):
    TRAIN[f"move_slider_{d}"] = [t.format(d=d) for t in _SLIDER]
TRAIN["open_drawer"] = [t.format(v="open", p="pull") for t in _DRAWER]
TRAIN["close_drawer"] = [t.format(v="close", p="push") for t in _DRAWER]
for c in COLORS:
    TRAIN[f"lift_{c}_block_table"] = [t.format(c=c) for t in _LIFT_TABLE]
    TRAIN[f"lift_{c}_block_slider"] = [t.format(c=c) for t in _LIFT_SLIDER]
    TRAIN[f"lift_{c}_block_drawer"] = [t.format(c=c) for t in _LIFT_DRAWER]
TRAIN["place_in_slider"] = _PLACE_SLIDER
TRAIN["place_in_drawer"] = _PLACE_DRAWER
TRAIN["push_into_drawer"] = [
    "push the object into the drawer", "push the block into the drawer", "slide the object into the drawer",
    "slide the block into the drawer", "sweep the object into the drawer", "sweep the block into the drawer",
    "push the object that it falls into the drawer",
]
TRAIN["stack_block"] = [
    "stack blocks on top of each other", "stack the blocks", "stack the object on top of another object",
    "place the block on top of another block", "place the grasped block on top of another block",
    "put the grasped block on top of a block", "put the block on top of another block",
    "stack the block on top of another block",
]
TRAIN["unstack_block"] = [
    "collapse the stacked blocks", "take off the stacked block", "unstack the blocks",
    "go to the tower of blocks and take off the top one", "remove a block from the stack",
    "take off the block that is on top of the other one", "remove the top block",
]
TRAIN["turn_on_lightbulb"] = [t.format(s="on", u="up") for t in _LIGHTBULB]
TRAIN["turn_off_lightbulb"] = [t.format(s="off", u="down") for t in _LIGHTBULB]
TRAIN["turn_on_led"] = [t.format(s="on") for t in _LED]
TRAIN["turn_off_led"] = [t.format(s="off") for t in _LED]

#: both published validation files (the later one is used by CALVIN's evaluation)
VALIDATION: dict[str, list[str]] = {}
for c in COLORS:
    for d in ("right", "left"):
        VALIDATION[f"rotate_{c}_block_{d}"] = [f"rotate the {c} block to the {d}", f"take the {c} block and rotate it to the {d}"]
        VALIDATION[f"push_{c}_block_{d}"] = [f"push the {c} block to the {d}", f"go push the {c} block {d}"]
    VALIDATION[f"lift_{c}_block_table"] = [f"pick up the {c} block", f"grasp and lift the {c} block"]
    VALIDATION[f"lift_{c}_block_slider"] = [f"pick up the {c} block in the sliding cabinet", f"lift the {c} block from the sliding cabinet"]
    VALIDATION[f"lift_{c}_block_drawer"] = [f"grasp the {c} block in the drawer", f"Take the {c} block from the drawer"]
for d in ("left", "right"):
    VALIDATION[f"move_slider_{d}"] = [f"slide the door to the {d}", f"push the sliding door to the {d} side"]
VALIDATION.update(
    open_drawer=["open the drawer", "pull the handle to open the drawer"],
    close_drawer=["close the drawer", "push the handle to close the drawer"],
    place_in_slider=["put the block in the sliding cabinet", "store the grasped block in the sliding cabinet"],
    place_in_drawer=["put the block in the drawer", "store the grasped block in the drawer"],
    push_into_drawer=["push the block into the drawer", "slide the block that it falls into the drawer"],
    stack_block=["stack the blocks", "stack the grasped block"],
    unstack_block=["unstack the blocks", "remove the stacked block"],
    turn_on_lightbulb=["turn on the light bulb", "use the switch to turn on the light bulb"],
    turn_off_lightbulb=["turn off the light bulb", "use the switch to turn off the light bulb"],
    turn_on_led=["turn on the led light", "press the button to turn on the led light"],
    turn_off_led=["turn off the led light", "press the button to turn off the led light"],
)
