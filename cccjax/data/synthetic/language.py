"""Instructions: a grammar that describes a path in R2R style, and the vocabulary it builds.

A path is first read as events: the turn at each step, computed from the real relative heading
between the way the agent faces (its start heading, then the direction of its last move) and the
next edge (straight < 25 deg <= slight < 60 deg <= left / right < 140 deg <= around; positive is
right, REFERENCE C6); up / down stairs from the edge elevation; the rooms it walks into (through a
doorway or not); hallways it walks along; landmarks it passes (objects seen within 2.6 m, with the
side they are on); and where it stops (next to a landmark seen within 2.4 m, in a room, in a doorway,
at the top / bottom of the stairs). Each instruction then keeps a random subset of the optional
events and realises them with synonyms, optional colour adjectives and a few clause orders, so the
three instructions of a path differ. Rooms and landmarks are only identifiable through vision (the
features show room types through doorways and objects at their bearing). Turns are in the words
except where the step's goal is: a turn into a new room mostly goes unsaid ("go into the kitchen"),
and a turn toward a landmark ahead mostly becomes "walk toward the sofa", as people write, so
language alone leaves the way ambiguous at those branch points and vision must resolve it.

Output is lower case with '.' and ',' only, so the reference tokenizer (REFERENCE C4) splits it
into words and punctuation exactly.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from typing import Iterable, Sequence

import numpy as np

from cccjax.constants import NUM_HEADINGS, VIEW_STEP
from cccjax.data.graphs import direction
from cccjax.data.vocab import split_sentence as tokenize  # the one tokenizer (REFERENCE C4)
from cccjax.data.synthetic.houses import House
from cccjax.data.synthetic.lexicon import CATEGORIES, LANDMARKS, ROOM_WORDS
from cccjax.data.synthetic.render import LANDMARK_MIN_WEIGHT, Rendered

SPECIALS = ("<PAD>", "<UNK>", "<EOS>")
PASS_RADIUS = 2.6
STOP_RADIUS = 2.4
# Choice (paper silent, synthetic world): how often a turn into a new room goes unsaid, and how
# often a turn toward a landmark ahead becomes "walk toward the x". Both make vision necessary.
ROOM_TURN_DROP = 0.8
TOWARD_PROB = 0.75
TURN_WITH_TOWARD = 0.3  # "turn left and walk toward the sofa"
TOWARD_WEIGHT = 0.35  # how clearly the chosen way's view must show that landmark


def build_vocab(instructions: Iterable[str], min_count: int) -> list[str]:
  """Specials, then words with count >= min_count by descending count, ties alphabetical."""
  counts = collections.Counter(t for s in instructions for t in tokenize(s))
  words = sorted((w for w, c in counts.items() if c >= min_count), key=lambda w: (-counts[w], w))
  return list(SPECIALS) + words


def _wrap(a: float) -> float:
  return (a + math.pi) % (2 * math.pi) - math.pi


def turn_class(rel: float) -> str:
  """Names a relative heading (radians, positive = clockwise = right)."""
  a = math.degrees(_wrap(rel))
  side = "right" if a > 0 else "left"
  if abs(a) < 25:
    return "straight"
  if abs(a) < 60:
    return "slight " + side
  if abs(a) < 140:
    return side
  return "around"


@dataclasses.dataclass
class Event:
  kind: str  # turn | stairs | enter | along | pass | stop
  turn: str = ""
  vert: str = ""  # stairs: up | down
  room: int = -1
  prev_room: int = -1
  via_door: bool = False
  obj: int = -1
  side: str = ""
  ahead: bool = False  # pass: the object lies roughly in the direction of the move
  toward: int = -1  # turn: a landmark that only the chosen way shows, or -1
  stop: str = ""  # stop: object | room | door | top | bottom
  flight: int = -1


@dataclasses.dataclass(frozen=True)
class Mention:
  objects: tuple[int, ...]  # object instances of the house
  category: str
  phrase: str


_TURN = {
    "left": ("turn left", "make a left", "take a left", "go left", "turn to your left",
             "make a left turn", "hang a left"),
    "right": ("turn right", "make a right", "take a right", "go right", "turn to your right",
              "make a right turn", "hang a right"),
    "slight left": ("turn slightly left", "bear left", "veer left", "make a slight left"),
    "slight right": ("turn slightly right", "bear right", "veer right", "make a slight right"),
    "around": ("turn around", "turn back", "turn all the way around"),
    "straight": ("walk forward", "go straight", "walk straight ahead", "head forward",
                 "go forward", "continue straight", "proceed forward", "keep walking straight",
                 "move forward"),
}
_ENTER = ("walk into the {r}", "go into the {r}", "enter the {r}", "head into the {r}",
          "step into the {r}", "continue into the {r}", "make your way into the {r}",
          "proceed into the {r}", "move into the {r}")
_ENTER_DOOR = ("go through the door into the {r}", "walk through the doorway into the {r}",
               "pass through the door into the {r}", "go through the doorway to the {r}")
_LEAVE = ("leave the {r}", "exit the {r}", "walk out of the {r}")
_ALONG = ("walk down the {r}", "go along the {r}", "continue down the {r}", "head down the {r}")
_STAIRS = {
    "up": ("go up the {s}", "walk up the {s}", "climb the {s}", "take the {s} up", "head up the {s}"),
    "down": ("go down the {s}", "walk down the {s}", "take the {s} down", "head down the {s}",
             "descend the {s}"),
}
_PASS = ("walk past the {o}", "pass the {o}", "go past the {o}", "walk by the {o}",
         "continue past the {o}", "go by the {o}", "walk alongside the {o}",
         "keep going past the {o}", "move past the {o}")
_STOP_OBJ = ("stop next to the {o}", "stop in front of the {o}", "wait by the {o}",
             "stand next to the {o}", "stop near the {o}", "wait near the {o}",
             "stop when you reach the {o}", "stop by the {o}", "stop beside the {o}",
             "wait beside the {o}", "stop close to the {o}", "stand in front of the {o}",
             "stop as soon as you get to the {o}", "wait once you get to the {o}")
_STOP_ROOM = ("stop in the {r}", "wait in the {r}", "stop once you are in the {r}",
              "stop inside the {r}", "wait inside the {r}", "stand in the {r}",
              "stop as soon as you enter the {r}")
_STOP_DOOR = ("stop in the doorway", "wait in the doorway", "stop at the door",
              "stand in the doorway", "stop in the door frame")
_STOP_STAIRS = {"top": ("stop at the top of the {s}", "wait at the top of the {s}"),
                "bottom": ("stop at the bottom of the {s}", "wait at the bottom of the {s}")}
_TOWARD = ("walk toward the {o}", "head toward the {o}", "go to the {o}", "make your way to the {o}",
           "approach the {o}", "walk over to the {o}", "head for the {o}")
_JOIN = (" and ", " then ", ", then ", " and then ", ", and ")


class Describer:
  """Reads paths of one house into events and writes instructions for them."""

  def __init__(self, house: House, rendered: Rendered):
    self.house = house
    self.rendered = rendered
    self.pos = house.pos
    self.obj_pos = np.stack([o.pos for o in house.objects]) if house.objects else np.zeros((0, 3))
    self.landmark = np.array([o.category in LANDMARKS and o.category != "stairs"
                              for o in house.objects], bool)
    self.nb = house.neighbours()
    self.stairs_of = collections.defaultdict(list)
    for k, o in enumerate(house.objects):
      if o.category == "stairs":
        self.stairs_of[o.flight].append(k)

  def room_of(self, vp: int) -> int:
    """The room a viewpoint stands in; -1 for doorways."""
    v = self.house.vps[vp]
    return -1 if v.kind == "door" else v.room

  def _near(self, vp: int, radius: float, exclude: Sequence[int] = ()) -> list[int]:
    if not len(self.obj_pos):
      return []
    d = np.hypot(*(self.obj_pos[:, :2] - self.pos[vp, :2]).T)
    ok = self.landmark & self.rendered.visible[vp] & (d <= radius)
    ok[list(exclude)] = False
    return [int(k) for k in np.argsort(d, kind="stable") if ok[k]]

  def _toward(self, u: int, v: int) -> int:
    """A landmark that the level view toward v shows clearly and no other way out of u shows."""
    if not len(self.obj_pos):
      return -1
    h, _ = direction(self.pos[[u] * len(self.nb[u])], self.pos[self.nb[u]])
    views = {w: int(round(float(hw) / VIEW_STEP)) % NUM_HEADINGS + NUM_HEADINGS
             for w, hw in zip(self.nb[u], h)}
    w_all = self.rendered.weights[u]  # (n_obj, 36)
    ok = self.landmark & self.rendered.visible[u] & (w_all[:, views[v]] >= TOWARD_WEIGHT)
    d_u = np.hypot(*(self.obj_pos[:, :2] - self.pos[u, :2]).T)
    d_v = np.hypot(*(self.obj_pos[:, :2] - self.pos[v, :2]).T)
    ok &= d_v < d_u  # the move gets closer to it
    for w, ix in views.items():
      if w != v and ix != views[v]:
        ok &= w_all[:, ix] < LANDMARK_MIN_WEIGHT
      elif w != v:
        ok[:] = False  # two ways in one view: a landmark cannot tell them apart
    if not ok.any():
      return -1
    return int(np.argmax(np.where(ok, w_all[:, views[v]], -1.0)))

  def events(self, path: Sequence[int], heading: float) -> list[Event]:
    h = self.house
    n = len(path)
    headings, elevations = direction(self.pos[list(path[:-1])], self.pos[list(path[1:])])
    out: list[Event] = []
    facing = heading
    last_room = self.room_of(path[0])
    if last_room < 0:  # starting in a doorway: the room behind the agent's first move
      d = h.doors[h.vps[path[0]].door]
      nxt = self.room_of(path[1])
      last_room = d.other(nxt) if nxt in d.rooms else d.rooms[0]
    door_since = False
    hall_steps = 0
    for t in range(n - 1):
      u, v = path[t], path[t + 1]
      turn = turn_class(headings[t] - facing)
      if h.vps[v].kind == "door" and t + 1 < n - 1 and abs(_wrap(headings[t] - facing)) < \
          math.radians(60):
        turn = "straight" if t > 0 else turn  # a jog through a doorway: the turn out of it counts
      else:
        facing = float(headings[t])
      e = math.degrees(elevations[t])
      if abs(e) > 15:
        vert = "up" if e > 0 else "down"
        flight = max(h.vps[u].flight, h.vps[v].flight) if h.vps[u].kind == "stair" else \
            h.vps[v].flight
        if not (out and out[-1].kind == "stairs" and out[-1].vert == vert):
          out.append(Event("stairs", turn=turn if (t == 0 or turn != "straight") else "",
                           vert=vert, flight=flight))
        last_room = h.vps[v].room
        continue
      if t == 0 or turn != "straight":
        out.append(Event("turn", turn=turn, toward=self._toward(u, v)))
      room = self.room_of(v)
      if room < 0:
        door_since = True
        continue
      if room != last_room:
        out.append(Event("enter", room=room, prev_room=last_room, via_door=door_since))
        hall_steps = 0
      elif h.rooms[room].type == "hallway":
        hall_steps += 1
        if hall_steps == 2:
          out.append(Event("along", room=room))
      door_since = False
      last_room = room
      if t + 1 < n - 1:
        near = self._near(v, PASS_RADIUS)
        if near:
          k = near[0]
          oh, _ = direction(self.pos[v], self.obj_pos[k])
          rel = math.degrees(_wrap(float(oh) - facing))
          side = "" if abs(rel) < 30 or abs(rel) > 150 else ("right" if rel > 0 else "left")
          out.append(Event("pass", obj=k, side=side, ahead=abs(rel) < 50))
    g = path[-1]
    gv = h.vps[g]
    if gv.kind == "door":
      out.append(Event("stop", stop="door"))
    elif gv.kind == "landing" and out and out[-1].kind == "stairs":
      out.append(Event("stop", stop="top" if out[-1].vert == "up" else "bottom",
                       flight=out[-1].flight))
    else:
      passed = [ev.obj for ev in out if ev.kind == "pass"]
      near = self._near(g, STOP_RADIUS, exclude=passed)
      out.append(Event("stop", stop="object" if near else "room", obj=near[0] if near else -1,
                       room=self.room_of(g)))
    return out

  # ---- realisation ------------------------------------------------------------------------------

  def _room_words(self, rng, room: int, prev: int = -1) -> str:
    t = self.house.rooms[room].type
    w = _pick(rng, ROOM_WORDS[t])
    if prev >= 0 and self.house.rooms[prev].type == t:
      w = _pick(rng, ("next", "other")) + " " + w
    return w

  def _obj_words(self, rng, k: int) -> str:
    o = self.house.objects[k]
    w = _pick(rng, CATEGORIES[o.category].words)
    if rng.random() < 0.3 and o.colour not in w:
      w = f"{o.colour} {w}"
    return w

  def instruction(self, events: list[Event], rng: np.random.Generator) -> tuple[str, list[Mention]]:
    mentions: list[Mention] = []
    clauses: list[str] = []
    keep_pass = 1 + int(rng.random() < 0.25)
    toward = -1  # a pass event already said as "walk toward the x"
    for i, ev in enumerate(events):
      nxt = events[i + 1] if i + 1 < len(events) else None
      if ev.kind == "turn":
        if ev.toward >= 0 and rng.random() < TOWARD_PROB:
          o = self._obj_words(rng, ev.toward)
          mentions.append(Mention((ev.toward,), self.house.objects[ev.toward].category, o))
          c = _pick(rng, _TOWARD).format(o=o)
          if ev.turn != "straight" and rng.random() < TURN_WITH_TOWARD:
            c = _pick(rng, _TURN[ev.turn]) + " and " + c
          clauses.append(c)
          continue
        # Where the step's goal is visible, people name it rather than the turn, so a follower
        # without vision cannot tell which way to go (the grounding check needs that).
        if nxt is not None and nxt.kind == "pass" and nxt.ahead and rng.random() < TOWARD_PROB:
          o = self._obj_words(rng, nxt.obj)
          mentions.append(Mention((nxt.obj,), self.house.objects[nxt.obj].category, o))
          clauses.append(_pick(rng, _TOWARD).format(o=o))
          toward = i + 1
          continue
        if nxt is not None and nxt.kind in ("enter", "along", "stairs") and (
            ev.turn == "straight" or rng.random() < ROOM_TURN_DROP):
          continue  # "walk into the kitchen" already says where to go
        if ev.turn.startswith("slight") and i > 0 and rng.random() < 0.7:
          continue  # people rarely mention the small bends of a route
        clauses.append(_pick(rng, _TURN[ev.turn]))
      elif ev.kind == "stairs":
        s = _pick(rng, CATEGORIES["stairs"].words)
        mentions.append(Mention(tuple(self.stairs_of[ev.flight]), "stairs", s))
        c = _pick(rng, _STAIRS[ev.vert]).format(s=s)
        if ev.turn and ev.turn != "straight":
          c = _pick(rng, _TURN[ev.turn]) + _pick(rng, (" and ", " then ")) + c
        clauses.append(c)
      elif ev.kind == "enter":
        r = self._room_words(rng, ev.room, ev.prev_room)
        if ev.via_door and rng.random() < 0.6:
          c = _pick(rng, _ENTER_DOOR).format(r=r)
        else:
          c = _pick(rng, _ENTER).format(r=r)
        if ev.prev_room >= 0 and rng.random() < 0.15:
          c = _pick(rng, _LEAVE).format(r=self._room_words(rng, ev.prev_room)) + " and " + c
        if nxt is not None and nxt.kind in ("turn", "pass") and rng.random() < 0.2:
          c = "once you are in the " + r + ","  # "once you are in the x, turn left"
        clauses.append(c)
      elif ev.kind == "along":
        if rng.random() < 0.7:
          clauses.append(_pick(rng, _ALONG).format(r=_pick(rng, ROOM_WORDS["hallway"])))
      elif ev.kind == "pass":
        if i == toward or keep_pass == 0 or rng.random() < 0.5:
          continue
        keep_pass -= 1
        o = self._obj_words(rng, ev.obj)
        mentions.append(Mention((ev.obj,), self.house.objects[ev.obj].category, o))
        c = _pick(rng, _PASS).format(o=o)
        if ev.side and rng.random() < 0.6:
          c += f" on your {ev.side}"
        clauses.append(c)
      elif ev.kind == "stop":
        clauses.append(self._stop(rng, ev, events, mentions))
    text = _join(rng, clauses)
    return text, mentions

  def _stop(self, rng, ev: Event, events: list[Event], mentions: list[Mention]) -> str:
    if ev.stop == "door":
      return _pick(rng, _STOP_DOOR)
    if ev.stop in ("top", "bottom"):
      s = _pick(rng, CATEGORIES["stairs"].words)
      mentions.append(Mention(tuple(self.stairs_of[ev.flight]), "stairs", s))
      return _pick(rng, _STOP_STAIRS[ev.stop]).format(s=s)
    just_entered = len(events) > 1 and events[-2].kind == "enter" and events[-2].room == ev.room
    if ev.stop == "object" and rng.random() < 0.85:
      o = self._obj_words(rng, ev.obj)
      mentions.append(Mention((ev.obj,), self.house.objects[ev.obj].category, o))
      c = _pick(rng, _STOP_OBJ).format(o=o)
      if ev.room >= 0 and not just_entered and rng.random() < 0.3:
        c += " in the " + self._room_words(rng, ev.room)
      return c
    if ev.room < 0:
      return _pick(rng, _STOP_DOOR)
    if just_entered and rng.random() < 0.5:
      return _pick(rng, ("stop", "stop there", "wait there", "stop right there"))
    return _pick(rng, _STOP_ROOM).format(r=self._room_words(rng, ev.room))


def _pick(rng: np.random.Generator, options: Sequence[str]) -> str:
  return options[int(rng.integers(len(options)))]


def _join(rng: np.random.Generator, clauses: list[str]) -> str:
  """Clauses into sentences of 1-3 clauses: 'a and b. c, then d.'"""
  sentences: list[str] = []
  i = 0
  while i < len(clauses):
    k = int(rng.integers(1, 4))
    part = clauses[i:i + k]
    i += k
    s = part[0]
    for c in part[1:]:
      s += " " + c if s.endswith(",") else _pick(rng, _JOIN) + c
    if s.endswith(","):  # a dangling "once you are in the x," takes the next clause
      if i < len(clauses):
        s += " " + clauses[i]
        i += 1
      else:
        s = s[:-1]
    sentences.append(s)
  return ". ".join(sentences) + "."
