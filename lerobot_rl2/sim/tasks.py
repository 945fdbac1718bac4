"""Tabletop tasks declared as data: a new variant is a :class:`TaskSpec` entry (or a YAML file), not code.

A task names the object to move (shape, size, colour), the container it must end up in or on, the
distractors, the instruction, the ranges of the randomized initial poses and the lighting. The built-in set
mirrors the paper's real-robot tasks — ``cube_in_toolbox``, ``carrot_on_plate`` (in-domain), ``tape_in_toolbox``
(unseen object), ``screwdriver_in_toolbox`` (unseen object + tape distractor) — plus OOD-prompt variants of the
first two (the same scene, another instruction): ``*_ood_prompt`` names nothing as trained ("the small crimson
block belongs with the tools"), ``*_ood_mild`` keeps the trained object and container names ("the red cube belongs
in the toolbox") — and a few more in-domain tasks of the same family.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

CONTAINERS = ("toolbox", "basket", "plate", "towel")
SPLITS = ("in_domain", "unseen_object", "ood_prompt", "shift", "custom")
SIZES = {"box": 3, "cylinder": 2, "capsule": 2, "sphere": 1}  # MuJoCo geom size entries per shape


class TaskSpecError(ValueError):
    """A task definition (a YAML task file, or ``--env.*``) that cannot be built, naming the field."""


def _numbers(value: object, n: int | None, where: str, lo: float | None = None, hi: float | None = None
             ) -> tuple[float, ...]:  # fmt: skip
    """``value`` as a tuple of ``n`` numbers (any count when None) within [lo, hi]."""
    if isinstance(value, str) or not hasattr(value, "__iter__"):
        raise TaskSpecError(f"{where} must be a list of {n or 'some'} numbers, got {value!r}")
    out = tuple(value)
    numeric = all(isinstance(x, int | float) and not isinstance(x, bool) for x in out)
    if not numeric or (n is not None and len(out) != n):
        raise TaskSpecError(f"{where} must be a list of {n or 'some'} numbers, got {value!r}")
    if (lo is not None and min(out, default=lo) < lo) or (hi is not None and max(out, default=hi) > hi):
        raise TaskSpecError(f"{where} must lie in [{lo}, {hi}], got {value!r}")
    return tuple(float(x) for x in out)


def _range(value: object, where: str, lo: float | None = None) -> tuple[float, float]:
    a, b = _numbers(value, 2, where, lo=lo)
    if a > b:
        raise TaskSpecError(f"{where} is a range [low, high] and its low {a} is above its high {b}")
    return a, b


@dataclass
class ObjectSpec:
    shape: str  # box | cylinder | capsule | sphere (MuJoCo geom types)
    size: tuple[float, ...]  # MuJoCo geom size (half extents / radius, half-length)
    rgba: tuple[float, float, float, float]
    mass: float = 0.05

    def __post_init__(self) -> None:
        if self.shape not in SIZES:
            raise TaskSpecError(f"object.shape={self.shape!r}: choose one of {list(SIZES)}")
        self.size = _numbers(self.size, SIZES[self.shape], f"object.size (a {self.shape})", lo=1e-4)
        self.rgba = _numbers(self.rgba, 4, "object.rgba", 0.0, 1.0)
        if not isinstance(self.mass, int | float) or isinstance(self.mass, bool) or self.mass <= 0:
            raise TaskSpecError(f"object.mass must be a positive number (kg), got {self.mass!r}")


@dataclass
class TaskSpec:
    name: str
    instruction: str
    object: ObjectSpec
    container: str  # toolbox | basket | plate | towel
    container_rgba: tuple[float, float, float, float] = (0.2, 0.35, 0.8, 1.0)
    distractors: dict[str, ObjectSpec] = field(default_factory=dict)
    object_xy: tuple[tuple[float, float], tuple[float, float]] = ((0.24, 0.32), (0.06, 0.14))  # x, y ranges
    container_xy: tuple[tuple[float, float], tuple[float, float]] = ((0.25, 0.32), (-0.16, -0.10))
    distractor_xy: tuple[tuple[float, float], tuple[float, float]] = ((0.34, 0.40), (0.0, 0.08))
    light: tuple[float, float] = (0.6, 0.8)  # headlight intensity range
    split: str = "in_domain"  # in_domain | unseen_object | ood_prompt | custom
    max_steps: int = 120

    def __post_init__(self) -> None:
        for name in ("name", "instruction"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name).strip():
                raise TaskSpecError(f"{name} must be a non-empty string, got {getattr(self, name)!r}")
        if self.container not in CONTAINERS:
            raise TaskSpecError(f"container={self.container!r}: choose one of {list(CONTAINERS)}")
        if self.split not in SPLITS:
            raise TaskSpecError(f"split={self.split!r}: choose one of {list(SPLITS)}")
        self.container_rgba = _numbers(self.container_rgba, 4, "container_rgba", 0.0, 1.0)
        for name in ("object_xy", "container_xy", "distractor_xy"):
            value = getattr(self, name)
            if isinstance(value, str) or not hasattr(value, "__len__") or len(value) != 2:
                raise TaskSpecError(f"{name} must be [[x_low, x_high], [y_low, y_high]], got {value!r}")
            setattr(self, name, tuple(_range(r, f"{name}[{i}]") for i, r in enumerate(value)))
        self.light = _range(self.light, "light", lo=0.0)
        if not isinstance(self.max_steps, int) or isinstance(self.max_steps, bool) or self.max_steps < 1:
            raise TaskSpecError(f"max_steps must be a positive integer, got {self.max_steps!r}")

    def to_dict(self) -> dict:
        return asdict(self)


def _obj(d: object, where: str = "object") -> ObjectSpec:
    if not isinstance(d, dict) or not {"shape", "size", "rgba"} <= set(d):
        raise TaskSpecError(f"{where} must be a mapping with shape, size and rgba (and optionally mass), got {d!r}")
    extra = set(d) - {"shape", "size", "rgba", "mass"}
    if extra:
        raise TaskSpecError(f"{where} has unknown fields {sorted(extra)}; known: mass, rgba, shape, size")
    try:
        return ObjectSpec(shape=d["shape"], size=d["size"], rgba=d["rgba"], mass=d.get("mass", 0.05))
    except TaskSpecError as e:
        raise TaskSpecError(str(e).replace("object.", f"{where}.", 1)) from None


def task_from_dict(d: dict) -> TaskSpec:
    """A TaskSpec from plain data (YAML / JSON / --env.* options), validated (:class:`TaskSpecError` names the
    field); unknown keys are an error."""
    if not isinstance(d, dict):
        raise TaskSpecError(f"a task must be a mapping of its fields, got {d!r}")
    known = set(TaskSpec.__dataclass_fields__)
    extra = set(d) - known
    if extra:
        raise TaskSpecError(f"unknown task fields {sorted(extra)}; known: {sorted(known)}")
    missing = [k for k in ("instruction", "object", "container") if k not in d]
    if missing:
        raise TaskSpecError(f"missing task fields {missing}")
    d = dict(d)
    d["object"] = _obj(d["object"])
    distractors = d.get("distractors", {})
    if not isinstance(distractors, dict):
        raise TaskSpecError(f"distractors must map names to objects, got {distractors!r}")
    d["distractors"] = {k: _obj(v, f"distractors[{k!r}]") for k, v in distractors.items()}
    return TaskSpec(**d)


CUBE = ObjectSpec("box", (0.015, 0.015, 0.015), (0.85, 0.1, 0.1, 1.0))
CARROT = ObjectSpec("capsule", (0.012, 0.03), (0.95, 0.5, 0.1, 1.0), mass=0.03)
TAPE = ObjectSpec("cylinder", (0.022, 0.012), (0.9, 0.85, 0.2, 1.0), mass=0.04)
SCREWDRIVER = ObjectSpec("capsule", (0.009, 0.045), (0.1, 0.5, 0.9, 1.0), mass=0.03)

_BUILTIN = [
    TaskSpec("cube_in_toolbox", "put the red cube in the toolbox", CUBE, "toolbox"),
    TaskSpec("carrot_on_plate", "put the carrot on the plate", CARROT, "plate", container_rgba=(0.95, 0.95, 0.95, 1)),
    TaskSpec("tape_in_toolbox", "put the tape in the toolbox", TAPE, "toolbox", split="unseen_object"),
    TaskSpec("screwdriver_in_toolbox", "put the screwdriver in the toolbox", SCREWDRIVER, "toolbox",
             distractors={"tape": TAPE}, split="unseen_object"),
    # more in-domain tasks of the same family, so a base learns the family rather than one motion
    TaskSpec("green_cube_in_basket", "put the green cube in the basket",
             replace(CUBE, rgba=(0.1, 0.7, 0.2, 1.0)), "basket", container_rgba=(0.55, 0.35, 0.15, 1)),
    TaskSpec("cube_on_towel", "put the red cube on the towel", CUBE, "towel", container_rgba=(0.3, 0.6, 0.9, 1)),
    TaskSpec("carrot_in_basket", "put the carrot in the basket", CARROT, "basket",
             container_rgba=(0.55, 0.35, 0.15, 1)),
]  # fmt: skip
_OOD = {
    "cube_in_toolbox": "the small crimson block belongs with the tools, take care of it",
    "carrot_on_plate": "set the orange vegetable down where dinner is served",
}
# milder OOD prompts: the object and the container named as in training, the rest worded as the OOD prompts
_OOD_MILD = {
    "cube_in_toolbox": "the red cube belongs in the toolbox, take care of it",
    "carrot_on_plate": "set the carrot down where dinner is served",
}
TASKS: dict[str, TaskSpec] = {t.name: t for t in _BUILTIN}
for _suffix, _table in (("ood_prompt", _OOD), ("ood_mild", _OOD_MILD)):
    for _name, _instruction in _table.items():
        TASKS[f"{_name}_{_suffix}"] = replace(TASKS[_name], name=f"{_name}_{_suffix}", instruction=_instruction,
                                              split="ood_prompt")  # fmt: skip
# visual and placement shifts: an in-domain task, its instruction as trained, one field of its scene outside the
# range its demos are recorded in (rl2-make-demos records the in-domain tasks as listed above)
_DIM_LIGHT = {"light": (0.25, 0.4)}
_FAR_OBJECT = {"object_xy": ((0.32, 0.36), (0.10, 0.16))}
_SHIFTS = {
    "cube_in_toolbox_dim_light": ("cube_in_toolbox", _DIM_LIGHT),
    "carrot_on_plate_far_object": ("carrot_on_plate", _FAR_OBJECT),
    "cube_in_toolbox_grey_toolbox": ("cube_in_toolbox", {"container_rgba": (0.5, 0.5, 0.5, 1.0)}),
    "carrot_on_plate_dim_light": ("carrot_on_plate", _DIM_LIGHT),
    "cube_in_toolbox_far_object": ("cube_in_toolbox", _FAR_OBJECT),
    "carrot_on_plate_green_plate": ("carrot_on_plate", {"container_rgba": (0.3, 0.75, 0.35, 1.0)}),
}
for _new, (_name, _fields) in _SHIFTS.items():
    TASKS[_new] = replace(TASKS[_name], name=_new, split="shift", **_fields)
IN_DOMAIN = [n for n, t in TASKS.items() if t.split == "in_domain"]


def load_task_file(path: str | Path) -> dict[str, TaskSpec]:
    """Tasks from a YAML/JSON file: ``{name: {instruction: ..., object: {...}, container: ..., ...}}``."""
    import json

    import yaml

    from lerobot_rl2.configs import resolve_table

    p = resolve_table(path, "--env.task_file")
    try:
        data = yaml.safe_load(p.read_text()) if p.suffix in (".yaml", ".yml") else json.loads(p.read_text())
    except (yaml.YAMLError, json.JSONDecodeError) as e:
        raise TaskSpecError(f"{p} is not valid {'YAML' if p.suffix in ('.yaml', '.yml') else 'JSON'}: {e}") from None
    if not isinstance(data, dict):
        raise TaskSpecError(f"{p} must map task names to their fields, got {type(data).__name__}")
    tasks = {}
    for name, spec in data.items():
        try:
            tasks[name] = task_from_dict({"name": name, **spec} if isinstance(spec, dict) else spec)
        except TaskSpecError as e:
            raise TaskSpecError(f"{p}: task {name!r}: {e}") from None
    return tasks


def get_task(name: str, task_file: str | Path | None = None) -> TaskSpec:
    tasks = {**TASKS, **(load_task_file(task_file) if task_file else {})}
    if name not in tasks:
        raise KeyError(f"unknown piperx task {name!r}; known: {sorted(tasks)} (or define it in --env.task_file)")
    return tasks[name]


def save_task_file(tasks: dict[str, TaskSpec], path: str | Path) -> Path:
    """Write tasks as a YAML file :func:`load_task_file` (and ``--env.task_file``) reads back."""
    import yaml

    data = {}
    for name, t in tasks.items():
        d = t.to_dict()
        d.pop("name")
        data[name] = d
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(yaml.safe_dump(data, sort_keys=False))
    return p


def rephrased_tasks(names: list[str], rephrases: dict[str, list[str]], task_file: str | Path | None = None,
                    suffix: str = "rephrase") -> dict[str, TaskSpec]:  # fmt: skip
    """Each task once per rephrase of its instruction in ``rephrases`` (a :func:`~lerobot_rl2.data.rephrases.
    load_rephrases` table), named ``<task>_<suffix><k>``: the same scene, told in other words."""
    from lerobot_rl2.data.rephrases import reworded

    specs = {name: get_task(name, task_file) for name in names}
    told = reworded({name: t.instruction for name, t in specs.items()}, rephrases, suffix)
    return {new: replace(specs[name], name=new, instruction=w, split="custom") for new, (name, w) in told.items()}
