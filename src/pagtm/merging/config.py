"""Configuration of one token-reduction method on the shared schedule.

The shared knobs (schedule, merge bookkeeping) are fields here; every other option belongs to
one method and is declared on its class (``options``: name -> :class:`Option`), so a method's
knobs, defaults and checks live in its own file, and passing another method's option is
refused instead of silently ignored.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any


@dataclass(frozen=True)
class Option:
    """One knob of a method: its published default, its type and the values it may take.

    kind: "bool" | "int" | "float" | "str"; choices: the allowed values of a str option;
    low/high: bounds of a number (``low_open``: strictly above low); none_ok: None is allowed;
    blocks: a block number or count, at most the model's depth (checked where the depth is
    known, :func:`pagtm.merging.check_feasible`).
    """

    default: Any
    kind: str
    doc: str = ""
    choices: tuple = ()
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    none_ok: bool = False
    blocks: bool = False

    def check_depth(self, name: str, value: Any, depth: int) -> None:
        """A ``blocks`` option above the model's depth would never take effect: refused."""
        if self.blocks and value is not None and value > depth:
            raise ValueError(f"option {name}={value} is beyond the model's {depth} blocks, so it would never take "
                             f"effect; use a value <= {depth}")

    def parse(self, name: str, text: str) -> Any:
        """A command-line value -> this option's kind (checked), or a ValueError naming it."""
        low = text.strip().lower()
        if self.none_ok and low in ("none", "null"):
            return None
        try:
            if self.kind == "bool":
                if low not in ("true", "false", "1", "0", "yes", "no"):
                    raise ValueError
                value: Any = low in ("true", "1", "yes")
            elif self.kind == "int":
                value = int(text)
            elif self.kind == "float":
                value = float(text)
            else:
                value = text
        except ValueError:
            raise ValueError(f"option {name}={text!r} must be a {self.kind} (default {self.default!r})") from None
        self.check(name, value)
        return value

    def describe(self) -> str:
        """``kind, default D[, choices/bounds]``: one line of ``pagtm methods``."""
        extra = []
        if self.choices:
            extra.append("one of " + ", ".join(map(str, self.choices)))
        if self.low is not None:
            extra.append(f"{'>' if self.low_open else '>='} {self.low:g}")
        if self.high is not None:
            extra.append(f"<= {self.high:g}")
        if self.blocks:
            extra.append("<= depth")
        if self.none_ok:
            extra.append("or none")
        return f"{self.kind}, default {self.default!r}" + (f" ({', '.join(extra)})" if extra else "")

    def check(self, name: str, value: Any) -> None:
        if value is None and self.none_ok:
            return
        ok = {
            "bool": lambda v: isinstance(v, bool),
            "int": lambda v: isinstance(v, int) and not isinstance(v, bool),
            "float": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v),
            "str": lambda v: isinstance(v, str),
        }[self.kind](value)
        if not ok:
            raise ValueError(f"option {name}={value!r} must be a {self.kind} (default {self.default!r})")
        if self.choices and value not in self.choices:
            raise ValueError(f"{name} must be " + " or ".join(repr(c) for c in self.choices) + f", got {value!r}")
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            raise ValueError(f"{name} must be {'>' if self.low_open else '>='} {self.low:g}, got {value!r}")
        if self.high is not None and value > self.high:
            raise ValueError(f"{name} must be <= {self.high:g}, got {value!r}")


# Knobs every method reads whose default is the method's own (``ReductionMethod.defaults``);
# the Option's default applies where a method declares none.
SHARED = {
    "size_weighted": Option(True, "bool", "merge as a size-weighted mean (ToMe) instead of a plain one"),
    "prop_attn": Option(False, "bool", "proportional attention: log(size) added to every key's logit (ToMe)"),
    "token_order": Option("original", "str", "order of the surviving tokens after a merge: 'original' (their "
                          "order before it) or 'tome' (ToMe's code: the tokens outside the destination set, "
                          "then the destination set)", choices=("original", "tome")),
}
# Options every method reads.
SHARED_OPTIONS = frozenset(SHARED) | {"tokens_per_layer", "record", "schedule", "stages"}


@dataclass(init=False)
class MergeConfig:
    """What to merge, how many, and the method's own options.

    Schedule (paper III-E): ``r`` is the fraction of the N input patch tokens removed in
    total; every one of the L blocks removes floor(floor(N * r) / L). ToMe's own form is
    ``tokens_per_layer``: a constant per block, or a list with one entry per block.
    ``schedule="stages"`` reduces at a few blocks only (``stages``, 1-based; default EViT's 4, 7,
    10 of 12, scaled to the depth) with the per-block schedule's FLOPs at that r
    (:func:`pagtm.merging.schedule.stage_removals`): a single frame pays 3 merge steps, not 12.
    ``size_weighted`` / ``prop_attn`` / ``token_order`` (:data:`SHARED`): None takes the
    method's default. Other keyword
    arguments are the method's options (``pagtm.merging.registry.method_class(m).options``),
    read back as attributes (``cfg.lambda_pos``).
    """

    method: str
    r: float | None
    tokens_per_layer: int | Sequence[int] | None
    size_weighted: bool | None
    prop_attn: bool | None
    token_order: str | None
    record: bool  # keep per-layer importance and protection for figures (small cost)
    options: dict = field(default_factory=dict)
    schedule: str = "blocks"  # "blocks" (every block, the paper's) or "stages"
    stages: tuple[int, ...] | None = None  # the stage blocks (1-based); None: the depth's default

    def __init__(self, method: str = "pagtm", r: float | None = 0.5, tokens_per_layer=None,
                 size_weighted: bool | None = None, prop_attn: bool | None = None,
                 token_order: str | None = None, record: bool = False, schedule: str = "blocks",
                 stages: Sequence[int] | None = None, **options: Any):
        from .registry import method_class, names

        cls = method_class(method)  # raises for an unknown name
        own = cls.options
        foreign = sorted(set(options) - set(own))
        if foreign:
            owners = {}
            for k in foreign:
                owner = next((m for m in names() if k in method_class(m).options), None)
                owners[k] = f" (a {owner} option)" if owner else ""
            if all(not o for o in owners.values()):
                valid = sorted(SHARED_OPTIONS | set(own))
                raise TypeError(f"unknown option(s) {', '.join(foreign)} for {method}; valid: {', '.join(valid)}")
            raise TypeError(
                f"{method} does not read option(s) " + ", ".join(f"{k}{owners[k]}" for k in foreign)
                + f"; {method} takes: {', '.join(sorted(SHARED_OPTIONS | set(own)))}"
            )
        if not isinstance(record, bool):
            raise ValueError(f"option record={record!r} must be a bool")
        shared = {"size_weighted": size_weighted, "prop_attn": prop_attn, "token_order": token_order}
        for name, value in shared.items():
            if value is None:
                shared[name] = cls.defaults.get(name, SHARED[name].default)
            SHARED[name].check(name, shared[name])
        if tokens_per_layer is not None:
            r = None
            per = [tokens_per_layer] if isinstance(tokens_per_layer, int) else list(tokens_per_layer)
            if any((not isinstance(t, int)) or isinstance(t, bool) or t < 0 for t in per):
                raise ValueError(f"tokens_per_layer must be non-negative integers, got {tokens_per_layer!r}")
        elif (r is None or isinstance(r, bool) or not isinstance(r, (int, float))
              or math.isnan(r) or not 0 <= r < 1):
            raise ValueError(f"r must be a fraction in [0, 1) (0.5 removes half the patch tokens), got {r!r}")
        self.schedule, self.stages = _check_schedule(schedule, stages, tokens_per_layer)
        self.method, self.r, self.tokens_per_layer, self.record = method, r, tokens_per_layer, record
        self.size_weighted, self.prop_attn = shared["size_weighted"], shared["prop_attn"]
        self.token_order = shared["token_order"]
        self.options = {name: options.get(name, opt.default) for name, opt in own.items()}
        for name, opt in own.items():
            opt.check(name, self.options[name])
        cls.check_options(self)

    def __getattr__(self, name: str) -> Any:
        options = self.__dict__.get("options")
        if options is not None and name in options:
            return options[name]
        raise AttributeError(f"{type(self).__name__} for {self.__dict__.get('method')!r} has no option {name!r}")

    def with_(self, **changes: Any) -> "MergeConfig":
        """A copy with some values changed (``tokens_per_layer=...`` switches to the per-layer form)."""
        values = dict(method=self.method, r=self.r, tokens_per_layer=self.tokens_per_layer,
                      size_weighted=self.size_weighted, prop_attn=self.prop_attn, token_order=self.token_order,
                      record=self.record, schedule=self.schedule, stages=self.stages, **self.options)
        values.update(changes)
        return MergeConfig(**values)

    @classmethod
    def from_options(cls, method: str, r: float | None, **options: Any) -> "MergeConfig":
        return cls(method=method, r=r, **options)

    def key(self) -> dict:
        """The fields as a dict for cache keys and reports; the schedule only where it is not the
        paper's per-block one (so per-block keys are those of releases before stage schedules)."""
        out = asdict(self)
        if self.schedule == "blocks":
            del out["schedule"], out["stages"]
        return out


def _check_schedule(schedule: Any, stages: Any, tokens_per_layer: Any) -> tuple[str, tuple[int, ...] | None]:
    """(schedule, stages) checked: a known schedule; stages only with ``schedule="stages"``, as
    increasing block numbers from 1; no ``tokens_per_layer`` beside a stage schedule."""
    from .schedule import SCHEDULES

    if schedule not in SCHEDULES:
        raise ValueError("schedule must be " + " or ".join(repr(s) for s in SCHEDULES) + f", got {schedule!r}")
    if schedule == "stages" and tokens_per_layer is not None:
        raise ValueError("tokens_per_layer sets every block's removals itself, and a stage schedule sets them from r: "
                         "drop tokens_per_layer to use the stage schedule, or drop schedule='stages' to keep it")
    if stages is None:
        return schedule, None
    if schedule != "stages":
        raise ValueError(f"stages={stages!r} is for schedule='stages' (got schedule={schedule!r}); pass "
                         "schedule='stages' too (CLI: --schedule stages)")
    if isinstance(stages, int) or not isinstance(stages, Sequence) or isinstance(stages, str):
        raise ValueError(f"stages must be a sequence of block numbers, e.g. (4, 7, 10), got {stages!r}")
    blocks = tuple(stages)
    if (not blocks or any(not isinstance(b, int) or isinstance(b, bool) or b < 1 for b in blocks)
            or list(blocks) != sorted(set(blocks))):
        raise ValueError(f"stages must be increasing block numbers from 1, e.g. (4, 7, 10), got {stages!r}")
    return schedule, blocks
