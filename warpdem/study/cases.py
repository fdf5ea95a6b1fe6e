"""What a study runs: the grid of settings (axes), the reference settings, the seeds, and the
window over which each run is measured. One :class:`Case` is one simulation; its key is a hash
of everything that determines its result, so a study that stops can resume where it stopped.

The defaults reproduce Table 1 of the seed report (the EDEM evaluation's 54 cases): time step
75 / 50 / 25 % of the Rayleigh time x feed 100 / 200 / 400 particles/s x grid cell 20.5 / 30.5 /
40.5 R_min x contact model linear spring / Hertz-Mindlin, plus, for each feed rate, reference
runs at 5 % of the Rayleigh time with Hertz-Mindlin and the engine's default grid cell.
A scene file may override them with a ``STUDY`` dict (see :func:`study_from_scene`).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
from dataclasses import asdict, dataclass, field

SWEEP = "sweep"
REFERENCE = "reference"

TABLE_1_AXES = {
    "rayleigh_fraction": [0.75, 0.5, 0.25],
    "feed_rate": [100.0, 200.0, 400.0],
    "grid_cell": [20.5, 30.5, 40.5],
    "contact_model": ["linear", "hertz_mindlin"],
}
"""The seed report's Table 1 (54 combinations)."""

TABLE_1_REFERENCE = {"rayleigh_fraction": 0.05, "grid_cell": 0.0, "contact_model": "hertz_mindlin"}
"""Reference settings: these axes are replaced, the others (the feed rate) enumerated."""


def _canonical(value):
    """A JSON-stable form of a parameter value (floats that are whole stay floats)."""
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, int):
        return value
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"study parameter values must be finite, got {value!r}")
        return value
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    raise ValueError(f"study parameter values must be numbers, strings or lists of them, got {value!r}")


@dataclass(frozen=True)
class Case:
    """One run of a study.

    Attributes:
        scene: path of the scene file.
        scene_digest: SHA-256 of the scene file's bytes (a changed scene is a new case).
        parameters: scene ``build()`` parameters, sorted by name.
        seed: the scene's ``seed`` parameter (random placement and sizes).
        duration: simulated time [s].
        window: (start, end) [s] of the measurement window.
        sample_interval: simulated time between samples [s].
        role: ``"sweep"`` or ``"reference"``.
    """

    scene: str
    scene_digest: str
    parameters: tuple
    seed: int
    duration: float
    window: tuple
    sample_interval: float
    role: str = SWEEP

    @property
    def settings(self) -> dict:
        return dict(self.parameters)

    @property
    def key(self) -> str:
        """16 hex digits of SHA-256 over what determines the result (not the path, nor the device)."""
        payload = {"scene": self.scene_digest, "parameters": [[k, v] for k, v in self.parameters],
                   "seed": self.seed, "duration": self.duration, "window": list(self.window),
                   "sample_interval": self.sample_interval}
        text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    @property
    def config_key(self) -> str:
        """The key of the settings alone (equal for every seed of one configuration)."""
        text = json.dumps([[k, v] for k, v in self.parameters], sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:12]

    def as_dict(self) -> dict:
        out = asdict(self)
        out["parameters"] = dict(self.parameters)
        out["window"] = list(self.window)
        out["key"] = self.key
        return out

    @classmethod
    def from_dict(cls, data: dict) -> "Case":
        return cls(scene=data["scene"], scene_digest=data["scene_digest"],
                   parameters=tuple(sorted(data["parameters"].items())), seed=int(data["seed"]),
                   duration=float(data["duration"]), window=tuple(data["window"]),
                   sample_interval=float(data["sample_interval"]), role=data.get("role", SWEEP))


def _seconds(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"study {name} must be a finite number of seconds, got {value!r}")
    return float(value)


def file_digest(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


@dataclass
class StudySpec:
    """A study: the scene, its axes and reference, the seeds and the measurement.

    Attributes:
        scene: path of the scene file (``build(**parameters)``, optional ``sensors(sim)``).
        axes: {scene parameter: values}; the sweep runs every combination.
        reference: {scene parameter: value} replacing those axes in the reference runs; the axes
            not named are enumerated, so each of their values gets its own reference.
        seeds: factory seeds; every configuration runs once per seed.
        duration: simulated time of each run [s].
        window: (start, end) [s]: statistics are taken over this part of each run.
        sample_interval: simulated time between samples [s] (forces, energies, velocities).
        fixed: further scene parameters given to every run.
    """

    scene: str
    axes: dict = field(default_factory=lambda: {k: list(v) for k, v in TABLE_1_AXES.items()})
    reference: dict = field(default_factory=lambda: dict(TABLE_1_REFERENCE))
    seeds: list = field(default_factory=lambda: [1, 2, 3])
    duration: float = 3.0
    window: tuple = (1.5, 3.0)
    sample_interval: float = 0.01
    fixed: dict = field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.scene, str) or not os.path.isfile(self.scene):
            raise ValueError(f"study scene file {self.scene!r} not found")
        self.scene = os.path.abspath(self.scene)
        if not isinstance(self.axes, dict) or not self.axes:
            raise ValueError("study axes must be a non-empty dict of parameter -> list of values")
        for name, values in self.axes.items():
            if not isinstance(name, str) or not name.isidentifier():
                raise ValueError(f"study axis names must be Python identifiers, got {name!r}")
            if not isinstance(values, (list, tuple)) or not values:
                raise ValueError(f"study axis {name!r} must list at least one value, got {values!r}")
            self.axes[name] = [_canonical(v) for v in values]
            if len(set(map(json.dumps, self.axes[name]))) != len(self.axes[name]):
                raise ValueError(f"study axis {name!r} repeats a value: {self.axes[name]}")
        for field_name in ("reference", "fixed"):
            if not isinstance(getattr(self, field_name), dict):
                raise ValueError(f"study {field_name} must be a dict of parameter -> value, "
                                 f"got {getattr(self, field_name)!r}")
        unknown = set(self.reference) - set(self.axes)
        if unknown:
            raise ValueError(f"study reference names {sorted(unknown)}, which are not axes {sorted(self.axes)}")
        self.reference = {k: _canonical(v) for k, v in self.reference.items()}
        if "seed" in self.axes or "seed" in self.fixed:
            raise ValueError("'seed' is set by the study's seeds, not by an axis or a fixed parameter")
        overlap = set(self.fixed) & set(self.axes)
        if overlap:
            raise ValueError(f"study parameters {sorted(overlap)} are both fixed and axes")
        self.fixed = {k: _canonical(v) for k, v in self.fixed.items()}
        if (not isinstance(self.seeds, (list, tuple)) or not self.seeds
                or any(not isinstance(s, int) or isinstance(s, bool) for s in self.seeds)):
            raise ValueError(f"study seeds must be a non-empty list of integers, got {self.seeds!r}")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"study seeds repeat a value: {self.seeds}")
        self.seeds = list(self.seeds)
        self.duration = _seconds("duration", self.duration)
        if not self.duration > 0.0:
            raise ValueError(f"study duration must be > 0 s, got {self.duration!r}")
        if not isinstance(self.window, (list, tuple)) or len(self.window) != 2:
            raise ValueError(f"study window must be (start, end) in s, got {self.window!r}")
        start, end = (_seconds("window", t) for t in self.window)
        if not 0.0 <= start < end <= self.duration:
            raise ValueError(f"study window must satisfy 0 <= start < end <= duration ({self.duration:g} s), "
                             f"got ({start:g}, {end:g})")
        self.window = (start, end)
        self.sample_interval = _seconds("sample_interval", self.sample_interval)
        if not 0.0 < self.sample_interval <= end - start:
            raise ValueError(f"study sample_interval must be in (0, {end - start:g}] s (the window), "
                             f"got {self.sample_interval!r}")

    def _case(self, settings: dict, seed: int, role: str, digest: str) -> Case:
        parameters = {**self.fixed, **settings}
        return Case(scene=self.scene, scene_digest=digest, parameters=tuple(sorted(parameters.items())), seed=seed,
                    duration=self.duration, window=tuple(self.window), sample_interval=self.sample_interval,
                    role=role)

    def configurations(self) -> list[dict]:
        """Every combination of the axes, in axis order."""
        names = list(self.axes)
        return [dict(zip(names, values)) for values in itertools.product(*(self.axes[n] for n in names))]

    def reference_configurations(self) -> list[dict]:
        """One reference per combination of the axes the reference does not replace."""
        free = [n for n in self.axes if n not in self.reference]
        combos = itertools.product(*(self.axes[n] for n in free))
        return [{**dict(zip(free, values)), **self.reference} for values in combos]

    def cases(self) -> list[Case]:
        """Reference runs first (they are the longest), then the sweep; each once per seed."""
        digest = file_digest(self.scene)
        out = [self._case(c, s, REFERENCE, digest) for c in self.reference_configurations() for s in self.seeds]
        out += [self._case(c, s, SWEEP, digest) for c in self.configurations() for s in self.seeds]
        return out

    def as_dict(self) -> dict:
        return {"scene": self.scene, "axes": self.axes, "reference": self.reference, "seeds": list(self.seeds),
                "duration": self.duration, "window": list(self.window), "sample_interval": self.sample_interval,
                "fixed": self.fixed}


def study_from_scene(module, scene_path: str, *, small: bool = False, **overrides) -> StudySpec:
    """The study a scene file defines, or Table 1.

    A scene's ``STUDY`` dict may give any :class:`StudySpec` field (``axes``, ``reference``,
    ``seeds``, ``duration``, ``window``, ``sample_interval``, ``fixed``) and a ``"small"`` dict
    of the same fields for the quick form (``--small``). ``overrides`` (not None) win.
    """
    study = dict(getattr(module, "STUDY", {}) or {})
    small_form = study.pop("small", {}) or {}
    if small:
        study.update(small_form)
    unknown = set(study) - {"axes", "reference", "seeds", "duration", "window", "sample_interval", "fixed"}
    if unknown:
        raise ValueError(f"scene {scene_path}: STUDY has unknown keys {sorted(unknown)}")
    study.update({k: v for k, v in overrides.items() if v is not None})
    return StudySpec(scene=scene_path, **study)
