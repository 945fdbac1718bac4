"""Which finished runs still count: a checkpoint's fingerprint per mode (a mode that runs no detector leaves the
detector out, so its runs survive a retrained detector or another α), and whether an eval run was made from this
checkpoint, start seed and episode count."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from lerobot_rl2.bases.loading import safetensors_parts
from lerobot_rl2.heads.calibration import STATE_FILE

DETECTOR_WEIGHTS = ("detector.",)  # the rl2 state dict's detector entries


def checkpoint_fingerprints(ckpt: Path, modes: list[str | None]) -> dict[str | None, str]:
    """:meth:`Pipeline.ckpt_fingerprint` of ``ckpt`` for each of ``modes``, its weights read once. A mode that runs no
    detector (all but ``compose_adaptive``; ``None``: the whole checkpoint) leaves out the detector's config and
    weights, so its runs stay valid when the detector is retrained or the alpha stage picks another α."""
    import hashlib

    config = json.loads((ckpt / "config.json").read_text())
    config.pop("pretrained_path", None)
    state_file = ckpt / STATE_FILE
    state = json.loads(state_file.read_text()) if state_file.is_file() else {}
    config = _located_by_content(config, state)
    tensors = safetensors_parts(ckpt / "model.safetensors")
    out = {}
    for mode in modes:
        detects = mode is None or mode == "compose_adaptive"
        c = {k: v for k, v in config.items() if detects or k != "detector"}
        learned = {k: v for k, v in state.items() if detects or k != "detector"}  # rl2_state.json: bands, α
        if not detects and "provenance" in learned:  # the detector's rollouts are the detector's
            learned["provenance"] = {k: v for k, v in learned["provenance"].items() if k != "detector_rollouts"}
        h = hashlib.sha256(json.dumps([c, learned], sort_keys=True).encode())
        for name in sorted(tensors):
            if detects or not name.startswith(DETECTOR_WEIGHTS):
                h.update(name.encode())
                h.update(tensors[name][0])
                h.update(tensors[name][1])
        out[mode] = h.hexdigest()[:16]
    return out


def _located_by_content(config: dict[str, Any], state: dict[str, Any]) -> dict[str, Any]:
    """``config`` with its paths replaced by what they hold, so that a checkpoint's identity does not depend on
    where its run dir lies (a copy, a moved dir, another clone): the base by the weights fingerprint its
    ``rl2_state.json`` provenance records (kept as a path where it records none), a rephrases table by its bytes."""
    import hashlib

    config = dict(config)
    if (state.get("provenance") or {}).get("base_weights"):  # the state's provenance covers the base's weights
        config.pop("base_policy_path", None)
    table = config.get("rephrases_path")
    if table and Path(table).is_file():
        config["rephrases_path"] = hashlib.sha256(Path(table).read_bytes()).hexdigest()
    return config


def finished_overall(out: Path, fingerprint: str, start_seed: int, episodes: int) -> dict[str, Any] | None:
    """The ``overall`` block of the lerobot-eval run in ``out`` if it was made from this checkpoint and start seed
    with this many episodes, else None."""
    info, ckpt = out / "eval_info.json", out / "rl2_checkpoint.json"
    if not (info.is_file() and ckpt.is_file()):
        return None
    made = json.loads(ckpt.read_text())
    if made["fingerprint"] != fingerprint or made.get("start_seed") != start_seed:
        return None
    overall = json.loads(info.read_text())["overall"]
    return overall if overall["n_episodes"] == episodes else None
