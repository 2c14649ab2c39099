"""What a synthetic house can contain and what it is called.

Room types and object categories each carry the words the instruction grammar may use for them
(synonyms give paraphrase variety) and, for objects, where they stand and how big they look. The
same names key the appearance codes in `render.py`, so one table drives both vision and language.
"""

from __future__ import annotations

import dataclasses

# Room type -> the phrases that name it (first one is canonical).
ROOM_WORDS: dict[str, tuple[str, ...]] = {
    "kitchen": ("kitchen",),
    "bedroom": ("bedroom",),
    "bathroom": ("bathroom", "washroom"),
    "hallway": ("hallway", "hall", "corridor"),
    "living room": ("living room", "lounge"),
    "dining room": ("dining room", "dining area"),
    "office": ("office", "study"),
    "stairs": ("stairwell", "landing"),
    "laundry room": ("laundry room", "utility room"),
    "gym": ("gym", "exercise room"),
    "entryway": ("entryway", "foyer", "entrance hall"),
    "closet": ("closet", "storage room"),
    "game room": ("game room", "playroom"),
}
ROOM_TYPES: tuple[str, ...] = tuple(sorted(ROOM_WORDS))


@dataclasses.dataclass(frozen=True)
class Category:
  words: tuple[str, ...]  # phrases that name it; first is canonical
  place: str  # "wall": against a wall, "centre": free-standing, "ceiling", "floor"
  height: float  # centre height above the floor, m
  size: float  # apparent radius, m (how wide an angle it fills at a given distance)
  colours: tuple[str, ...]


_ANY = ("white", "black", "brown", "grey", "red", "blue", "green", "beige", "yellow",
        "orange", "purple", "pink")
_WOOD = ("brown", "white", "black", "wooden")

# Landmark categories: named by instructions.
LANDMARKS: dict[str, Category] = {
    "sofa": Category(("sofa", "couch"), "centre", 0.45, 0.9, _ANY),
    "armchair": Category(("armchair",), "centre", 0.45, 0.5, _ANY),
    "coffee table": Category(("coffee table",), "centre", 0.3, 0.5, _WOOD),
    "tv": Category(("tv", "television"), "wall", 1.2, 0.55, ("black", "grey")),
    "fireplace": Category(("fireplace",), "wall", 0.6, 0.7, ("white", "grey", "red")),
    "painting": Category(("painting", "picture"), "wall", 1.6, 0.45, _ANY),
    "plant": Category(("plant", "potted plant"), "centre", 0.7, 0.35, ("green",)),
    "fridge": Category(("fridge", "refrigerator"), "wall", 0.9, 0.5, ("white", "grey", "black")),
    "stove": Category(("stove", "oven"), "wall", 0.5, 0.4, ("white", "black", "grey")),
    "sink": Category(("sink",), "wall", 0.9, 0.35, ("white", "grey")),
    "island": Category(("kitchen island", "island"), "centre", 0.5, 0.8, _WOOD),
    "dining table": Category(("dining table", "table"), "centre", 0.4, 0.8, _WOOD),
    "chandelier": Category(("chandelier",), "ceiling", 2.3, 0.4, ("white", "black")),
    "cabinet": Category(("cabinet", "cupboard"), "wall", 0.7, 0.5, _WOOD),
    "bed": Category(("bed",), "centre", 0.35, 1.0, _ANY),
    "dresser": Category(("dresser", "chest of drawers"), "wall", 0.5, 0.5, _WOOD),
    "wardrobe": Category(("wardrobe",), "wall", 1.0, 0.6, _WOOD),
    "lamp": Category(("lamp",), "centre", 1.2, 0.25, ("white", "black", "red")),
    "mirror": Category(("mirror",), "wall", 1.5, 0.4, ("white", "grey")),
    "bathtub": Category(("bathtub", "tub"), "wall", 0.3, 0.8, ("white",)),
    "toilet": Category(("toilet",), "wall", 0.35, 0.35, ("white",)),
    "shower": Category(("shower",), "wall", 1.1, 0.5, ("white", "grey")),
    "desk": Category(("desk",), "wall", 0.4, 0.6, _WOOD),
    "bookshelf": Category(("bookshelf", "bookcase"), "wall", 1.0, 0.6, _WOOD),
    "computer": Category(("computer",), "wall", 0.9, 0.3, ("black", "grey", "white")),
    "washer": Category(("washing machine", "washer"), "wall", 0.45, 0.4, ("white", "grey")),
    "dryer": Category(("dryer",), "wall", 0.45, 0.4, ("white", "grey")),
    "treadmill": Category(("treadmill",), "centre", 0.5, 0.7, ("black", "grey")),
    "exercise bike": Category(("exercise bike",), "centre", 0.6, 0.5, ("black", "red")),
    "piano": Category(("piano",), "wall", 0.6, 0.7, ("black", "brown", "white")),
    "pool table": Category(("pool table",), "centre", 0.4, 1.0, ("green", "blue", "red")),
    "bench": Category(("bench",), "wall", 0.4, 0.5, _WOOD),
    "coat rack": Category(("coat rack",), "wall", 1.2, 0.3, _WOOD),
    "clock": Category(("clock",), "wall", 1.9, 0.2, ("white", "black", "brown")),
    "window": Category(("window",), "wall", 1.5, 0.6, ("white",)),
    "rug": Category(("rug", "carpet"), "floor", 0.02, 0.9, _ANY),
    "shelves": Category(("shelves", "shelf"), "wall", 1.1, 0.5, _WOOD),
    "microwave": Category(("microwave",), "wall", 1.3, 0.25, ("white", "black", "silver")),
    "dishwasher": Category(("dishwasher",), "wall", 0.45, 0.35, ("white", "silver")),
    "nightstand": Category(("nightstand", "bedside table"), "wall", 0.35, 0.3, _WOOD),
    "crib": Category(("crib",), "centre", 0.5, 0.5, ("white", "brown", "blue")),
    "towel rack": Category(("towel rack",), "wall", 1.1, 0.3, ("silver", "white")),
    "filing cabinet": Category(("filing cabinet",), "wall", 0.6, 0.35, ("grey", "black")),
    "printer": Category(("printer",), "wall", 0.8, 0.25, ("black", "white")),
    "ironing board": Category(("ironing board",), "wall", 0.8, 0.4, ("white", "blue")),
    "statue": Category(("statue", "sculpture"), "centre", 1.0, 0.35, ("white", "grey", "black")),
    "fish tank": Category(("fish tank", "aquarium"), "wall", 1.0, 0.5, ("blue",)),
    "ottoman": Category(("ottoman", "footstool"), "centre", 0.25, 0.35, _ANY),
    "grandfather clock": Category(("grandfather clock",), "wall", 1.1, 0.35, ("brown", "black")),
    "shoe rack": Category(("shoe rack",), "wall", 0.3, 0.35, _WOOD),
    "umbrella stand": Category(("umbrella stand",), "wall", 0.4, 0.2, ("black", "silver")),
    "wine rack": Category(("wine rack",), "wall", 0.9, 0.4, _WOOD),
    "radiator": Category(("radiator", "heater"), "wall", 0.4, 0.35, ("white", "silver")),
    "punching bag": Category(("punching bag",), "centre", 1.3, 0.3, ("red", "black")),
    "dartboard": Category(("dartboard",), "wall", 1.7, 0.2, ("black", "red")),
    "toy chest": Category(("toy chest",), "wall", 0.3, 0.35, ("red", "blue", "yellow")),
    "stairs": Category(("stairs", "staircase", "steps"), "stairs", 1.0, 1.2, _WOOD),
}

# Clutter: seen, never named. Distractors for the vision model.
CLUTTER: dict[str, Category] = {
    "box": Category(("box",), "centre", 0.25, 0.3, ("brown",)),
    "basket": Category(("basket",), "centre", 0.2, 0.25, ("brown",)),
    "stool": Category(("stool",), "centre", 0.35, 0.25, _WOOD),
    "vase": Category(("vase",), "centre", 0.8, 0.15, _ANY),
    "bin": Category(("bin",), "wall", 0.3, 0.2, ("grey", "black")),
    "pillow": Category(("pillow",), "centre", 0.4, 0.2, _ANY),
    "bag": Category(("bag",), "centre", 0.3, 0.2, _ANY),
    "shoes": Category(("shoes",), "wall", 0.05, 0.2, _ANY),
    "chair": Category(("chair",), "centre", 0.45, 0.35, _WOOD),
    "poster": Category(("poster",), "wall", 1.6, 0.3, _ANY),
}
CATEGORIES: dict[str, Category] = {**LANDMARKS, **CLUTTER}
COLOURS: tuple[str, ...] = tuple(sorted({c for cat in CATEGORIES.values() for c in cat.colours}))

# Which landmarks a room type may hold (weights; one instance per category per room).
PALETTES: dict[str, dict[str, float]] = {
    "kitchen": {"microwave": 1, "dishwasher": 1, "wine rack": 0.4, "fridge": 3, "stove": 2, "sink": 2, "island": 1.5, "cabinet": 1, "window": 1,
                "clock": 0.5, "plant": 0.5},
    "bedroom": {"nightstand": 1.5, "crib": 0.4, "toy chest": 0.3, "radiator": 0.3, "bed": 4, "dresser": 1.5, "wardrobe": 1.5, "lamp": 1, "mirror": 1, "tv": 0.5,
                "painting": 1, "window": 1, "rug": 0.5},
    "bathroom": {"towel rack": 1.5, "radiator": 0.4, "bathtub": 2, "toilet": 2, "sink": 2, "mirror": 2, "shower": 1.5, "cabinet": 0.5},
    "hallway": {"statue": 0.6, "grandfather clock": 0.6, "shoe rack": 0.5, "radiator": 0.5, "painting": 2, "plant": 1.5, "rug": 1, "clock": 1, "bench": 0.7, "coat rack": 0.5,
                "mirror": 0.7, "window": 0.7},
    "living room": {"fish tank": 0.5, "ottoman": 0.7, "statue": 0.4, "sofa": 4, "tv": 2, "fireplace": 1.5, "coffee table": 2, "armchair": 1.5,
                    "plant": 1, "painting": 1, "rug": 1, "lamp": 0.7, "piano": 0.5,
                    "bookshelf": 0.5},
    "dining room": {"wine rack": 0.7, "grandfather clock": 0.4, "fish tank": 0.3, "dining table": 4, "chandelier": 2, "cabinet": 1, "painting": 1, "plant": 1,
                    "window": 1, "clock": 0.5},
    "office": {"filing cabinet": 1.5, "printer": 1, "desk": 4, "computer": 2, "bookshelf": 2, "lamp": 1, "armchair": 0.7, "plant": 0.7,
               "window": 0.7},
    "stairs": {"statue": 0.5, "grandfather clock": 0.4, "window": 1, "painting": 1, "plant": 1, "clock": 0.5},
    "laundry room": {"ironing board": 1.5, "washer": 3, "dryer": 3, "sink": 1, "shelves": 1.5, "cabinet": 0.7},
    "gym": {"punching bag": 1.2, "treadmill": 3, "exercise bike": 2, "mirror": 1.5, "tv": 1, "bench": 1},
    "entryway": {"shoe rack": 1.5, "umbrella stand": 1.2, "statue": 0.5, "coat rack": 2, "bench": 2, "mirror": 1, "plant": 1, "rug": 1, "clock": 1},
    "closet": {"shoe rack": 1, "ironing board": 0.5, "shelves": 3, "wardrobe": 1, "mirror": 1},
    "game room": {"dartboard": 1.5, "toy chest": 0.7, "fish tank": 0.5, "pool table": 4, "tv": 1.5, "sofa": 1, "armchair": 1, "painting": 1},
}
assert set(PALETTES) == set(ROOM_WORDS)
assert all(c in LANDMARKS for p in PALETTES.values() for c in p)
