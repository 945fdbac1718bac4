"""What a checkpoint learned besides its weights: the detector's conformal bands and chosen α, and whether it holds
a trained contrastive verifier. It lives in ``rl2_state.json`` next to ``model.safetensors`` (the config holds
hyperparameters only) and is validated when it is read: a bad file fails at load with its path and the field.

``detector.bands`` maps each instruction (and ``"*"``, the combined band of every task, for instructions without a
band of their own) to ``{α: band}``, each band the detector-score limit at every inference step of a policy that
replans every ``replan_steps`` env steps (+inf never flags, -inf always does; NaN is refused). ``alpha`` is the α
of the instructions with a band of their own,
``task_alphas`` overrides it per instruction, ``unseen_alpha`` is the combined band's (all chosen by
``rl2-train-detector`` and ``rl2-pipeline``'s alpha stage; ``--policy.detector.alpha`` / ``unseen_alpha`` override
them at run time). ``novelty`` (optional) is the first-step novelty test (:mod:`lerobot_rl2.heads.novelty`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_rl2.heads.conformal import COMBINED_BAND
from lerobot_rl2.heads.novelty import NoveltyError, NoveltyTest

STATE_FILE = "rl2_state.json"
FORMAT = 1


class CalibrationError(ValueError):
    """A detector calibration (or ``rl2_state.json``) that cannot be used as it is."""


def _alpha(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0.0 < float(value) < 1.0:
        raise CalibrationError(f"{where} must be an α in (0, 1), got {value!r}")
    return float(value)


@dataclass
class DetectorCalibration:
    """Conformal bands keyed by instruction and α, and the α that run (see the module doc)."""

    bands: dict[str, dict[float, np.ndarray]]
    replan_steps: int
    alpha: float
    unseen_alpha: float | None = None
    task_alphas: dict[str, float] = field(default_factory=dict)
    novelty: NoveltyTest | None = None  # the first-step novelty test (lerobot_rl2.heads.novelty), when calibrated
    where: str = "detector calibration"  # for errors: the file it came from

    def __post_init__(self) -> None:
        w = self.where
        if COMBINED_BAND not in self.bands:
            raise CalibrationError(f'{w}: detector.bands needs the combined band "{COMBINED_BAND}" (for instructions '
                                   "without a band of their own)")  # fmt: skip
        if not isinstance(self.replan_steps, int) or self.replan_steps <= 0:
            raise CalibrationError(f"{w}: detector.replan_steps must be a positive integer, got {self.replan_steps!r}")
        alphas = self.alphas
        for task, per in self.bands.items():
            if sorted(per) != alphas:
                raise CalibrationError(f"{w}: detector.bands[{task!r}] has α {sorted(per)}, the others {alphas}: every "
                                       "instruction's bands cover the same α")  # fmt: skip
            for a, band in per.items():
                values = np.asarray(band, dtype=np.float64)
                if values.ndim != 1 or len(values) == 0 or np.isnan(values).any():
                    raise CalibrationError(f"{w}: detector.bands[{task!r}][{a}] must be a non-empty list of "
                                           "numbers, no NaN (a NaN band never flags: steering off)")  # fmt: skip
        named = [("detector.alpha", self.alpha), ("detector.unseen_alpha", self.unseen_alpha),
                 *((f"detector.task_alphas[{t!r}]", a) for t, a in self.task_alphas.items())]  # fmt: skip
        for name, a in named:
            if a is not None:
                self.check_alpha(a, f"{w}: {name}")
        unknown = [t for t in self.task_alphas if t not in self.bands or t == COMBINED_BAND]
        if unknown:
            raise CalibrationError(f"{w}: detector.task_alphas names {unknown}, which have no band of their own "
                                   f"(instructions with one: {self.instructions})")  # fmt: skip

    @property
    def alphas(self) -> list[float]:
        return sorted(self.bands[COMBINED_BAND])

    @property
    def instructions(self) -> list[str]:
        """The instructions with a band of their own."""
        return [t for t in self.bands if t != COMBINED_BAND]

    def check_alpha(self, a: float, where: str) -> float:
        """``a`` if it is one of the calibrated α, else a :class:`CalibrationError` naming ``where`` and the choices."""
        a = _alpha(a, where)
        if not any(math.isclose(a, b, abs_tol=1e-9) for b in self.alphas):
            raise CalibrationError(f"{where}={a} has no calibrated band; choose one of {self.alphas} (or re-run "
                                   "rl2-train-detector with --alphas including it)")  # fmt: skip
        return a

    def band(self, task: str, per_task: bool = True, alpha: float | None = None,
             unseen_alpha: float | None = None) -> np.ndarray:  # fmt: skip
        """The band an observation of instruction ``task`` runs: its own at its α (``task_alphas``, else ``alpha``)
        when ``per_task`` and it has one, else the combined band at ``unseen_alpha`` (``per_task``; else ``alpha``).
        ``alpha`` / ``unseen_alpha``: run-time overrides of the stored choices (``--policy.detector.*``)."""
        if per_task and task in self.bands and task != COMBINED_BAND:
            a = alpha if alpha is not None else self.task_alphas.get(task, self.alpha)
            return self._at(task, a)
        if per_task:
            a = unseen_alpha if unseen_alpha is not None else self.unseen_alpha
            if a is None:
                a = alpha if alpha is not None else self.alpha
        else:
            a = alpha if alpha is not None else self.alpha
        return self._at(COMBINED_BAND, a)

    def _at(self, task: str, a: float) -> np.ndarray:
        per = self.bands[task]
        key = min(per, key=lambda b: abs(b - a))
        return np.asarray(per[key], dtype=np.float32)

    def to_json(self) -> dict[str, Any]:
        out = {"replan_steps": self.replan_steps, "alpha": self.alpha, "unseen_alpha": self.unseen_alpha,
               "task_alphas": dict(self.task_alphas),
               "bands": {t: {repr(a): [float(x) for x in np.asarray(b).reshape(-1)] for a, b in sorted(per.items())}
                         for t, per in self.bands.items()}}  # fmt: skip
        if self.novelty is not None:
            out["novelty"] = self.novelty.to_json()
        return out

    @classmethod
    def from_json(cls, data: Any, where: str) -> DetectorCalibration:
        """Parse and validate ``rl2_state.json``'s ``detector`` entry (``where``: the file, for errors)."""
        if not isinstance(data, dict):
            raise CalibrationError(f"{where}: detector must be an object, got {type(data).__name__}")
        missing = [k for k in ("bands", "replan_steps", "alpha") if k not in data]
        if missing:
            raise CalibrationError(f"{where}: detector has no {missing}")
        raw = data["bands"]
        if not isinstance(raw, dict) or not all(isinstance(per, dict) for per in raw.values()):
            raise CalibrationError(f"{where}: detector.bands must map each instruction to {{α: [band values]}}")
        bands: dict[str, dict[float, np.ndarray]] = {}
        for task, per in raw.items():
            bands[task] = {}
            for a, values in per.items():
                try:
                    alpha = _alpha(float(a), f"{where}: detector.bands[{task!r}] key")
                except ValueError:
                    raise CalibrationError(f"{where}: detector.bands[{task!r}] has the key {a!r}, not an α") from None
                if not isinstance(values, list) or not all(isinstance(x, int | float) for x in values):
                    raise CalibrationError(f"{where}: detector.bands[{task!r}][{a}] must be a list of numbers")
                bands[task][alpha] = np.asarray(values, dtype=np.float32)
        task_alphas = data.get("task_alphas") or {}
        if not isinstance(task_alphas, dict):
            raise CalibrationError(f"{where}: detector.task_alphas must map instructions to α")
        try:
            novelty = None if data.get("novelty") is None else NoveltyTest.from_json(data["novelty"], where)
        except NoveltyError as e:
            raise CalibrationError(str(e)) from None
        return cls(bands=bands, replan_steps=data["replan_steps"], alpha=_alpha(data["alpha"], f"{where}: detector"
                   ".alpha"), unseen_alpha=data.get("unseen_alpha"), task_alphas=dict(task_alphas), novelty=novelty,
                   where=where)  # fmt: skip


def make_calibration(bands: dict[str, dict[float, Any]], replan_steps: int, alpha: float | None = None,
                     unseen_alpha: float | None = None) -> DetectorCalibration:  # fmt: skip
    """A calibration from ``{instruction or "*": {α: band values}}`` (shorter bands edge-padded to the longest);
    ``alpha`` defaults to the smallest α."""
    values = {t: {float(a): np.asarray(b, dtype=np.float32).reshape(-1) for a, b in per.items()}
              for t, per in bands.items()}  # fmt: skip
    lengths = [len(v) for per in values.values() for v in per.values()]
    if not lengths or min(lengths) == 0:
        raise CalibrationError("detector bands must hold at least one value each")
    length = max(lengths)
    padded = {t: {a: np.pad(v, (0, length - len(v)), mode="edge") for a, v in per.items()} for t, per in values.items()}
    alphas = sorted({a for per in padded.values() for a in per})
    return DetectorCalibration(bands=padded, replan_steps=int(replan_steps),
                               alpha=alphas[0] if alpha is None else float(alpha),
                               unseen_alpha=None if unseen_alpha is None else float(unseen_alpha))  # fmt: skip


@dataclass
class RL2State:
    """``rl2_state.json``: the detector's calibration (None until ``rl2-train-detector``), whether the checkpoint
    holds a trained contrastive verifier (``rl2-train-verifier``), and the provenance of its heads: fingerprints of
    what made them (``base_weights``: the base VLA the heads were trained with; ``steering_data``: the steering
    head's training dataset; ``detector_rollouts``: its rollout datasets', in order). Each is of content, not of
    where it lies: a moved run keeps them."""

    detector: DetectorCalibration | None = None
    contrastive_verifier: bool = False
    provenance: dict[str, Any] = field(default_factory=dict)

    def save(self, directory: Path) -> Path:
        path = Path(directory) / STATE_FILE
        data = {"format": FORMAT, "detector": None if self.detector is None else self.detector.to_json(),
                "contrastive_verifier": self.contrastive_verifier, "provenance": self.provenance}  # fmt: skip
        path.write_text(json.dumps(data, indent=2) + "\n")
        return path

    @classmethod
    def load(cls, directory: str | Path) -> RL2State:
        """The state saved in ``directory`` (a fresh one where there is no file: an untrained checkpoint)."""
        path = Path(directory) / STATE_FILE
        if not path.is_file():
            return cls()
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise CalibrationError(f"{path} is not valid JSON: {e}") from None
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            got = data.get("format") if isinstance(data, dict) else type(data).__name__
            raise CalibrationError(f"{path}: expected an object with format {FORMAT}, got {got!r}")
        det = data.get("detector")
        flag = data.get("contrastive_verifier", False)
        if not isinstance(flag, bool):
            raise CalibrationError(f"{path}: contrastive_verifier must be true or false, got {flag!r}")
        provenance = data.get("provenance", {})
        if not isinstance(provenance, dict):
            raise CalibrationError(f"{path}: provenance must be an object, got {type(provenance).__name__}")
        return cls(detector=None if det is None else DetectorCalibration.from_json(det, str(path)),
                   contrastive_verifier=flag, provenance=provenance)  # fmt: skip


# the config fields that held learned state before rl2_state.json (section -> fields)
LEGACY_FIELDS = {"detector": ("band_tasks", "band_alphas", "band_length", "band_replan_steps", "task_alphas"),
                 "verifier": ("contrastive_trained",)}  # fmt: skip
LEGACY_BANDS = "detector_bands"  # the weights' tensor (tasks, α, steps) of that layout
CONVERT_HINT = "convert it once with `rl2-convert-checkpoint --path=<checkpoint dir>`"


def legacy_fields(config: dict) -> list[str]:
    """The learned-state fields of the earlier layout in a config.json dict (``section.field``)."""
    return [f"{sec}.{k}" for sec, keys in LEGACY_FIELDS.items() for k in keys if k in (config.get(sec) or {})]


def convert_legacy_checkpoint(directory: str | Path) -> RL2State | None:
    """Move an earlier checkpoint's learned state out of its config.json (``detector.band_*``, ``task_alphas``,
    the chosen ``alpha`` / ``unseen_alpha``, ``verifier.contrastive_trained``) and its weights
    (``detector_bands``) into ``rl2_state.json``; the files are rewritten in place, the bands and choices kept
    exactly. Returns the state, or None when the checkpoint already has the current layout."""
    from safetensors.torch import load_file, save_file

    directory = Path(directory)
    config_file, weights_file = directory / "config.json", directory / "model.safetensors"
    config = json.loads(config_file.read_text())
    if not legacy_fields(config):
        return None
    det, ver = config.get("detector") or {}, config.get("verifier") or {}
    tasks, alphas = det.pop("band_tasks", []) or [], [float(a) for a in det.pop("band_alphas", []) or []]
    length, replan = det.pop("band_length", 0), det.pop("band_replan_steps", 0)
    task_alphas = det.pop("task_alphas", {}) or {}
    weights = load_file(str(weights_file)) if weights_file.is_file() else {}
    values = weights.pop(LEGACY_BANDS, None)
    calibration = None
    if length and tasks and alphas:
        shape = None if values is None else tuple(values.shape)
        if shape != (len(tasks), len(alphas), length):
            raise CalibrationError(f"{weights_file}: {LEGACY_BANDS} should be ({len(tasks)}, {len(alphas)}, {length}) "
                                   f"as config.json's detector.band_* say, got {shape}")  # fmt: skip
        bands = {t: {a: values[i, j].numpy() for j, a in enumerate(alphas)} for i, t in enumerate(tasks)}
        calibration = DetectorCalibration(bands=bands, replan_steps=int(replan or config.get("n_action_steps") or 1),
                                          alpha=float(det.get("alpha") or alphas[0]),
                                          unseen_alpha=det.get("unseen_alpha"), task_alphas=dict(task_alphas),
                                          where=str(directory))  # fmt: skip
    det["alpha"] = det["unseen_alpha"] = None  # the choices now live in rl2_state.json; the config may override them
    state = RL2State(detector=calibration, contrastive_verifier=bool(ver.pop("contrastive_trained", False)))
    state.save(directory)
    if weights_file.is_file():
        save_file(weights, str(weights_file), metadata={"format": "pt"})
    config_file.write_text(json.dumps(config, indent=4))
    return state


def checkpoint_file_dir(path: str | Path, filename: str, hub_kwargs: dict[str, Any]) -> Path | None:
    """The local folder holding ``filename`` of a checkpoint (a folder, or a Hub id whose file is downloaded);
    None for a Hub checkpoint without it (the file is optional: an untrained checkpoint)."""
    if Path(path).is_dir():
        return Path(path)
    from huggingface_hub import hf_hub_download
    from huggingface_hub.errors import EntryNotFoundError

    keys = ("revision", "cache_dir", "force_download", "proxies", "token", "local_files_only")
    try:
        return Path(hf_hub_download(repo_id=str(path), filename=filename,
                                    **{k: hub_kwargs[k] for k in keys if k in hub_kwargs})).parent  # fmt: skip
    except EntryNotFoundError:
        return None


def check_heads_file(model_file: str, state: dict[str, Any], here: str) -> None:
    """Before the heads load: ``model_file`` is whole, is not of the layout before ``rl2_state.json``, and its
    tensors have the shapes of ``state`` (the policy's state dict; ``here`` describes its configuration for the
    error: torch would only report a size mismatch)."""
    from safetensors import safe_open

    from lerobot_rl2.bases.loading import check_safetensors

    check_safetensors(model_file, "The rl2 heads' weights")
    bad = []
    with safe_open(model_file, framework="pt") as f:
        if LEGACY_BANDS in f.keys():  # noqa: SIM118
            raise CalibrationError(f"{model_file} holds detector bands in its weights, the layout before "
                                   f"rl2_state.json: {CONVERT_HINT}")  # fmt: skip
        for key in f.keys():  # noqa: SIM118 - safe_open handles are not iterable
            saved = tuple(f.get_slice(key).get_shape())
            if key in state and saved != tuple(state[key].shape):
                bad.append(f"{key}: saved {saved}, here {tuple(state[key].shape)}")
    if bad:
        raise ValueError(
            f"The rl2 heads in {model_file} do not fit this configuration: {'; '.join(bad[:3])}. {here} Use the base "
            "and --policy.latent.* / --policy.steering.* the heads were trained with, or retrain them (lerobot-train "
            "--policy.type=rl2 ...)."
        )


def check_provenance(state: RL2State, base_dir: Path, base_path: str, training_data: Path | None = None) -> None:
    """Heads steer the latents of the base they were trained with: ``state`` whose ``base_weights`` fingerprint is
    not the base's at ``base_dir`` (``base_path``: how the user named it) is refused. Records this base, and the
    steering head's ``training_data`` (a LeRobotDataset root) when given, for the next save."""
    from lerobot_rl2.bases.loading import BaseCheckpointError, weights_fingerprint
    from lerobot_rl2.data.inputs import dataset_fingerprint

    try:
        here = weights_fingerprint(base_dir)
    except BaseCheckpointError:  # weights in another format: nothing to compare
        return
    made = state.provenance.get("base_weights")
    if made is not None and made != here:
        raise ValueError(
            f"These rl2 heads were trained with a base whose weights fingerprint is {made}, and "
            f"--policy.base_policy_path={base_path} has {here}: heads steer the latents of the base they were trained "
            "with. Set --policy.base_policy_path to that base, or train heads for this one (rl2-extract-latents, then "
            "lerobot-train --policy.type=rl2)."
        )
    state.provenance["base_weights"] = here
    if training_data is not None and (training_data / "meta" / "info.json").is_file():
        state.provenance["steering_data"] = dataset_fingerprint(training_data)


def heads_fingerprint(policy: Any) -> str | None:
    """What an rl2 policy's actions depend on besides its base, for provenance of what it records: its mode, sampling
    and verifier settings and its heads' weights (less the detector, which only ``compose_adaptive`` reads). None
    in ``vanilla`` mode, where the base acts alone (its rollouts stay valid when the heads are retrained)."""
    import dataclasses
    import hashlib

    import torch

    config = policy.config
    if config.mode == "vanilla":
        return None
    settings = {"mode": config.mode, "sampling": dataclasses.asdict(config.sampling),
                "verifier": dataclasses.asdict(config.verifier)}  # fmt: skip
    h = hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode())
    for name, tensor in sorted(policy.state_dict().items()):
        if config.mode != "compose_adaptive" and name.startswith("detector."):
            continue
        t = tensor.detach().to("cpu").contiguous()
        h.update(json.dumps([name, str(t.dtype), list(t.shape)]).encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:16]
