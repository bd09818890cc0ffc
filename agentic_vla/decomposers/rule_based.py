"""The embedded decomposer: a small grammar of manipulation instructions (ARS backend (a)).

Not a lookup table of the registered tasks: any instruction built from the verbs below parses.

1. Clauses. The instruction is split at sentence punctuation and "then", and at "and" or "," when a
   verb follows ("... and close it"); an "and" followed by anything else joins noun phrases
   ("both the soup and the sauce", "between the plate and the ramekin", "the yellow and white mug").
2. A clause is ``[filler] VERB OBJECTS [particle] (RELATION NOUN-PHRASE)*``. Fillers before the verb
   are skipped ("could you open ..."). Determiners are stripped from noun phrases, "of" phrases are
   kept ("the bottom drawer of the cabinet"), "both moka pots" becomes "moka pot 1" and "moka pot 2"
   (the environments' own naming of same-category objects). For put-like and push verbs the last
   relation is where the object goes (the target); every other relation describes which object is
   meant ("the black bowl between the plate and the ramekin", "from the stove") and goes into the
   text of the reach step. A clause without a verb after "and" reuses the previous verb
   ("put the bowl on the plate and the cube in the basket").
3. Expansion, with the gripper's state tracked across clauses so that nothing is grasped twice:
   pick up -> reach, grasp, lift; grab -> reach, grasp; lift -> (reach, grasp,) lift; put/place/...
   -> (reach, grasp, lift,) place; open/close/turn on/turn off -> reach + that skill; push -> reach +
   push. Pronouns: "it" after put-like verbs is the held object ("pick up the bowl and place it"),
   otherwise the most recently mentioned thing ("put the bowl in the drawer and close it", "turn on the
   stove and put the pot on it"); so does a bare relation ("open the drawer and put the bowl inside").

The place text names the spatial relation ("place the chocolate pudding to the right of the plate");
``target`` holds the reference object only ("plate"), which is what a critic can find in the scene.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from agentic_vla.errors import InvalidInstructionError
from agentic_vla.subgoals import SubGoal

# Verb phrases (longest first when matched) -> the action they ask for. "turn"/"switch" alone wait
# for a particle after the object ("turn the stove on").
_VERBS: dict[tuple[str, ...], str] = {
    **{(v,): "reach" for v in ("reach", "approach", "touch")},
    **{tuple(p.split()): "reach" for p in ("reach for", "reach toward", "reach towards", "go to")},
    **{(v,): "grasp" for v in ("grab", "grasp", "grip", "hold", "seize")},
    **{(v,): "pick" for v in ("pick", "take", "get", "fetch", "retrieve")},
    ("pick", "up"): "pick",
    **{(v,): "lift" for v in ("lift", "raise", "elevate", "hoist")},
    **{(v,): "place" for v in ("put", "place", "set", "drop", "move", "stack", "fit", "insert", "transfer",
                               "bring", "carry", "deposit", "lay", "position", "hang", "load", "relocate")},
    ("open",): "open",
    **{(v,): "close" for v in ("close", "shut")},
    **{(v, "on"): "turn_on" for v in ("turn", "switch", "power")},
    **{(v, "off"): "turn_off" for v in ("turn", "switch", "power")},
    ("turn",): "turn", ("switch",): "turn",
    **{(v,): "push" for v in ("push", "slide", "shove", "press", "nudge")},
}
_MAX_VERB_LEN = max(map(len, _VERBS))

# Relation phrases -> canonical relation. "the" is spelled out where people say it.
_RELATIONS: dict[tuple[str, ...], str] = {
    **{tuple(p.split()): "on top of" for p in ("on top of", "onto the top of", "on the top of", "atop")},
    **{tuple(p.split()): "in front of" for p in ("in front of", "to the front of", "at the front of",
                                                 "in the front of", "front of")},
    **{tuple(p.split()): "behind" for p in ("behind", "in back of", "to the back of", "at the back of",
                                            "back of")},
    **{tuple(p.split()): f"to the {side} of" for side in ("left", "right")
       for p in (f"to the {side} of", f"on the {side} of", f"at the {side} of", f"{side} of",
                 f"to the {side} side of", f"on the {side} side of")},
    **{tuple(p.split()): "next to" for p in ("next to", "beside", "besides", "near", "close to", "by")},
    ("between",): "between",
    **{tuple(p.split()): "in" for p in ("in", "into", "in to", "inside", "inside of", "within")},
    **{tuple(p.split()): "on" for p in ("on", "onto", "on to", "upon")},
    **{tuple(p.split()): "above" for p in ("above", "over")},
    **{tuple(p.split()): "under" for p in ("under", "underneath", "below", "beneath")},
    **{tuple(p.split()): "to" for p in ("to", "toward", "towards")},
    **{tuple(p.split()): "at" for p in ("at",)},
    **{tuple(p.split()): "from" for p in ("from", "off", "off of", "out of")},
}
_MAX_RELATION_LEN = max(map(len, _RELATIONS))
_SOURCE = "from"  # a relation that says where the object is, never where it goes

_DETERMINERS = {"the", "a", "an", "its", "their", "this", "that", "these", "those", "some", "my", "your",
                "our", "his", "her"}
_PRONOUNS = {"it", "them", "itself", "themselves"}
_COLORS = {"red", "green", "blue", "yellow", "white", "black", "orange", "purple", "pink", "brown", "gray",
           "grey", "silver", "golden", "gold", "dark", "light"}
_COUNTS = {"both": 2, "two": 2, "three": 3, "2": 2, "3": 3}
_ORDINALS = ("first", "second", "third")
# Words that end a noun phrase without starting anything: adverbs and verb particles.
_NP_STOPS = {"carefully", "gently", "slowly", "quickly", "please", "now", "again", "there", "here", "away",
             "up", "down", "then"}
# Words skipped between a clause boundary and its verb ("and then finally put ...").
_FILLERS = {"then", "please", "also", "finally", "next", "now", "afterwards", "first", "carefully", "gently"}
_HARD_BREAKS = {".", ";", ":", "!", "?", "then"}
_SOFT_BREAKS = {"and", ","}

_EXAMPLE_OBJECTS = {"open": "drawer", "close": "drawer", "turn_on": "stove", "turn_off": "stove", "turn": "stove",
                    "push": "plate"}  # for error messages

_TOKEN = re.compile(r"[a-z0-9]+(?:'s)?|[.,;:!?]")


@dataclass(frozen=True)
class _Mention:
    name: str  # what goes into SubGoal.object / target, e.g. "black bowl", "moka pot 2"
    phrase: str  # how a sub-goal's text says it, e.g. "the black bowl", "the second moka pot"


@dataclass(frozen=True)
class _Pronoun:
    word: str  # "it", "them", or "" for a bare relation ("put the bowl inside")


@dataclass
class _Clause:
    kind: str  # a value of _VERBS, "turn" resolved to turn_on/turn_off
    text: str  # the clause as written, for error messages
    objects: list[_Mention] | _Pronoun
    descriptions: list[tuple[str, list[_Mention] | _Pronoun]] = field(default_factory=list)
    relation: str = ""
    target: list[_Mention] | _Pronoun | None = None


def tokenize(text: str) -> list[str]:
    return _TOKEN.findall(text.lower())


def _match(table: dict[tuple[str, ...], str], tokens: list[str], i: int, longest: int) -> tuple[str | None, int]:
    """The longest phrase of ``table`` starting at tokens[i]: (value, length) or (None, 0)."""
    for length in range(min(longest, len(tokens) - i), 0, -1):
        value = table.get(tuple(tokens[i:i + length]))
        if value is not None:
            return value, length
    return None, 0


def _verb_at(tokens: list[str], i: int) -> tuple[str | None, int]:
    kind, length = _match(_VERBS, tokens, i, _MAX_VERB_LEN)
    if kind == "close" and tokens[i + 1:i + 2] == ["to"]:  # "close to the plate" is a relation
        return None, 0
    return kind, length


def _starts_clause(tokens: list[str], i: int) -> bool:
    while i < len(tokens) and tokens[i] in _FILLERS:
        i += 1
    return i < len(tokens) and _verb_at(tokens, i)[0] is not None


def split_clauses(tokens: list[str]) -> list[list[str]]:
    clauses, current = [], []
    for i, token in enumerate(tokens):
        if token in _HARD_BREAKS or (token in _SOFT_BREAKS and _starts_clause(tokens, i + 1)):
            clauses.append(current)
            current = []
        else:
            current.append(token)
    clauses.append(current)
    return [c for c in clauses if c]


def _singular(word: str) -> str:
    if word.endswith("ies") and len(word) > 4:
        return word[:-3] + "y"
    if word.endswith(("ches", "shes", "xes", "sses")):
        return word[:-2]
    if word.endswith("s") and not word.endswith(("ss", "us")) and len(word) > 3:
        return word[:-1]
    return word


def _np_ends(tokens: list[str], i: int) -> bool:
    return (tokens[i] in _NP_STOPS or tokens[i] in _SOFT_BREAKS
            or _match(_RELATIONS, tokens, i, _MAX_RELATION_LEN)[0] is not None)


def _noun_phrase(tokens: list[str], i: int) -> tuple[list[_Mention] | _Pronoun | None, int]:
    """One noun phrase at tokens[i] (several objects for "both moka pots"), or None if there is none."""
    count = 1
    if i < len(tokens) and tokens[i] in _COUNTS:
        count = _COUNTS[tokens[i]]
        i += 1 + (tokens[i + 1:i + 2] == ["of"])  # "both of the pots"
    while i < len(tokens) and tokens[i] in _DETERMINERS:
        i += 1
    if i < len(tokens) and tokens[i] in _PRONOUNS:
        return _Pronoun(tokens[i]), i + 1
    words: list[str] = []
    while i < len(tokens) and not _np_ends(tokens, i):
        words.append(tokens[i])
        i += 1
        # "yellow and white mug": an "and" right after colours only joins adjectives.
        if (tokens[i:i + 1] == ["and"] and all(w in _COLORS for w in words)
                and i + 1 < len(tokens) and tokens[i + 1] not in _DETERMINERS):
            words.append("and")
            i += 1
    if not words:
        return None, i
    name = " ".join(words)
    head = words.index("of") - 1 if "of" in words else len(words) - 1
    singular = " ".join(words[:head] + [_singular(words[head])] + words[head + 1:])
    if count > 1 and singular != name:  # "both moka pots": one mention per object
        return [_Mention(f"{singular} {k + 1}", f"the {_ORDINALS[k]} {singular}") for k in range(count)], i
    return [_Mention(name, f"the {name}")], i


def _objects(tokens: list[str], i: int) -> tuple[list[_Mention] | _Pronoun | None, int]:
    """The verb's objects: noun phrases joined by "and" / "," ("both the soup and the sauce")."""
    first, i = _noun_phrase(tokens, i)
    if not isinstance(first, list):
        return first, i
    mentions = list(first)
    while i < len(tokens) and tokens[i] in _SOFT_BREAKS:
        j = i + 1 + (tokens[i] == "," and tokens[i + 1:i + 2] == ["and"])  # "a, b, and c"
        more, j = _noun_phrase(tokens, j)
        if not isinstance(more, list):
            break
        mentions += more
        i = j
    return mentions, i


def _relation_object(tokens: list[str], i: int, relation: str) -> tuple[list[_Mention] | _Pronoun, int]:
    """The noun phrase after a relation; "between" takes two ("between the plate and the ramekin")."""
    np, i = _noun_phrase(tokens, i)
    if relation == "between" and isinstance(np, list) and tokens[i:i + 1] == ["and"]:
        second, j = _noun_phrase(tokens, i + 1)
        if isinstance(second, list):
            names = np + second
            return [_Mention(" and ".join(m.name for m in names), " and ".join(m.phrase for m in names))], j
    return (np if np is not None else _Pronoun("")), i


def _parse_body(tokens: list[str], i: int, kind: str, verb: str, text: str) -> tuple[_Clause, int]:
    objects, i = _objects(tokens, i)
    if objects is None:
        example = _EXAMPLE_OBJECTS.get(kind, "bowl")
        raise InvalidInstructionError(f"{verb!r} in {text!r} has no object: say what to {verb}, "
                                      f"e.g. '{verb} the {example}'")
    while i < len(tokens) and tokens[i] in ("up", "down"):  # "pick the bowl up", "set it down on ..."
        i += 1
    if kind == "turn":  # "turn the stove on"
        if tokens[i:i + 1] not in (["on"], ["off"]):
            raise InvalidInstructionError(f"{text!r}: say 'turn on' or 'turn off'")
        kind = f"turn_{tokens[i]}"
        i += 1
    relations = []
    while i < len(tokens) and tokens[i] not in _SOFT_BREAKS:
        relation, length = _match(_RELATIONS, tokens, i, _MAX_RELATION_LEN)
        if relation is None:
            i += 1  # an adverb or a word the grammar does not know: it cannot change the plan
            continue
        np, i = _relation_object(tokens, i + length, relation)
        relations.append((relation, np))
    clause = _Clause(kind, text, objects)
    goes_somewhere = [k for k, (relation, _) in enumerate(relations) if relation != _SOURCE]
    if kind in ("place", "push") and goes_somewhere:
        clause.relation, clause.target = relations.pop(goes_somewhere[-1])
    clause.descriptions = relations
    return clause, i


def _find_verb(tokens: list[str]) -> tuple[int, str | None, int]:
    """The clause's verb (position, kind, length), skipping what comes before it ("could you ...").
    A verb must come before the first noun phrase: in "the open drawer", "open" is no verb."""
    for k, token in enumerate(tokens):
        kind, length = _verb_at(tokens, k)
        if kind or token in _DETERMINERS:
            return k, kind, length
    return len(tokens), None, 0


def parse_clauses(instruction: str) -> list[_Clause]:
    clauses = []
    for tokens in split_clauses(tokenize(instruction)):
        start, kind, length = _find_verb(tokens)
        if kind is None:
            continue  # nothing to do in this clause ("thanks")
        verb, text = " ".join(tokens[start:start + length]), " ".join(tokens)
        clause, i = _parse_body(tokens, start + length, kind, verb, text)
        clauses.append(clause)
        while i < len(tokens) and tokens[i] in _SOFT_BREAKS:  # gapping: "... and the cube in the basket"
            if _noun_phrase(tokens, i + 1)[0] is None:
                break
            clause, i = _parse_body(tokens, i + 1, clause.kind, verb, text)
            clauses.append(clause)
    return _carry_groups_one_by_one(clauses)


def _carry_groups_one_by_one(clauses: list[_Clause]) -> list[_Clause]:
    """"pick up both cubes and put them in the basket": a gripper carries one object at a time, so
    a group picked up and then put somewhere is moved object by object by the put alone."""
    merged: list[_Clause] = []
    for clause in clauses:
        previous = merged[-1] if merged else None
        if (previous is not None and previous.kind in ("grasp", "pick", "lift") and isinstance(previous.objects, list)
                and len(previous.objects) > 1 and clause.kind == "place" and isinstance(clause.objects, _Pronoun)):
            clause.objects = previous.objects
            clause.descriptions = previous.descriptions + clause.descriptions
            merged.pop()
        merged.append(clause)
    return merged


class _Planner:
    """Expands clauses into sub-goals, tracking what the gripper holds and what was mentioned."""

    def __init__(self) -> None:
        self.held: str | None = None
        self.lifted = False
        self.mentions: list[_Mention] = []  # in order of appearance, for pronouns
        self.groups: list[list[_Mention]] = []  # multi-object mentions, for "them"
        self.subgoals: list[SubGoal] = []

    def _resolve(self, ref: _Pronoun, clause: _Clause, exclude: list[_Mention], prefer_held: bool) -> list[_Mention]:
        if ref.word in ("them", "themselves") and self.groups:
            return self.groups[-1]
        if prefer_held and self.held:
            return [next(m for m in reversed(self.mentions) if m.name == self.held)]
        candidates = [m for m in self.mentions if m not in exclude]
        if not candidates:
            if not ref.word:  # a bare "inside" with nothing to be inside of: no target
                return []
            raise InvalidInstructionError(f"{ref.word!r} in {clause.text!r} refers to nothing mentioned before it: "
                                          "name the object instead")
        return [candidates[-1]]

    def _mentioned(self, mentions: list[_Mention]) -> None:
        self.mentions += mentions
        if len(mentions) > 1 and mentions not in self.groups:
            self.groups.append(mentions)

    def _add(self, text: str, skill: str, obj: _Mention, target: str = "") -> None:
        self.subgoals.append(SubGoal(text, skill, obj.name, target))

    def _hold(self, obj: _Mention, description: str, lift: bool) -> None:
        if self.held != obj.name:
            self._add(f"reach {obj.phrase}{description}", "reach", obj)
            self._add(f"grasp {obj.phrase}", "grasp", obj)
            self.held, self.lifted = obj.name, False
        if lift and not self.lifted:
            self._add(f"lift {obj.phrase}", "lift", obj)
            self.lifted = True

    def add(self, clause: _Clause) -> None:
        transport = clause.kind in ("grasp", "pick", "lift", "place")
        # Resolved pronouns count as mentions too: in "put the mug in it and close it" the second
        # "it" is what the first one named.
        objects = clause.objects
        if isinstance(objects, _Pronoun):
            objects = self._resolve(objects, clause, [], prefer_held=transport)
        self._mentioned(objects)
        description = ""
        for relation, ref in clause.descriptions:
            mentions = self._resolve(ref, clause, objects, False) if isinstance(ref, _Pronoun) else ref
            self._mentioned(mentions)
            description += "".join(f" {relation} {m.phrase}" for m in mentions)
        target = clause.target or []
        if isinstance(target, _Pronoun):
            target = self._resolve(target, clause, objects, prefer_held=False)
        self._mentioned(target)
        target = target[0] if target else None
        # "move the bowl to the plate" places it on the plate; a push goes "to" a place.
        relation = "on" if clause.kind == "place" and clause.relation == "to" else clause.relation
        where = f" {relation} {target.phrase}" if target else ""
        for obj in objects:
            if clause.kind == "reach":
                self._add(f"reach {obj.phrase}{description}", "reach", obj)
            elif transport:
                self._hold(obj, description, lift=clause.kind != "grasp")
                if clause.kind == "place":
                    self._add(f"place {obj.phrase}{where}", "place", obj, target.name if target else "")
                    self.held, self.lifted = None, False
            else:  # articulations and push: approach, then act; whatever is held stays held
                self._add(f"reach {obj.phrase}{description}", "reach", obj)
                verb = clause.kind.replace("_", " ")
                self._add(f"{verb} {obj.phrase}{where}", clause.kind, obj, target.name if target else "")


_VERB_LIST = "pick up, grab, lift, put, place, move, stack, open, close, turn on, turn off, push"


def parse_instruction(instruction: str) -> list[SubGoal]:
    """Sub-goals of a manipulation instruction; InvalidInstructionError if nothing in it is actionable."""
    clauses = parse_clauses(instruction)
    if not clauses:
        raise InvalidInstructionError(f"found no manipulation verb in {instruction!r}: start with one of "
                                      f"{_VERB_LIST} (e.g. 'put the bowl on the plate')")
    planner = _Planner()
    for clause in clauses:
        planner.add(clause)
    return planner.subgoals


class RuleBasedDecomposer:
    """Decomposer backend "rule": the grammar above, deterministic, no model server needed."""

    name = "rule"
    last_source = "rule"

    def decompose(self, instruction: str) -> list[SubGoal]:
        return parse_instruction(instruction)
