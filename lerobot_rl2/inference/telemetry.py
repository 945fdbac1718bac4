"""Inference telemetry on disk (``--policy.telemetry_dir``): what each replanning step did, so a user can see
when steering fired and what it chose.

``telemetry.jsonl`` holds one JSON object per replanning step and observation: ``episode_batch`` (counts
``policy.reset()`` calls, i.e. lerobot-eval's rollout batches), ``env`` (index in the batch), ``step``, ``branch``
(``rephrase`` / ``compose`` / the mode), ``detector_score``, ``band``, ``prompt``, ``prompt_index``,
``sample_index``, ``spread`` (mean per-dim std of the candidates), ``weights`` (per-candidate VLA weight w).
When a batch ends (next ``reset()``, or the policy is freed / the process exits) ``episode_batch_<k>.png``
plots env 0: detector score vs band and the branch per step, and the candidate chunks of its steps, base
(w = 1) vs steered.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


class TelemetryWriter:
    def __init__(self, directory: str | Path, n_action_steps: int):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.n_action_steps = n_action_steps
        self.batch = 0
        self._steps: list[Any] = []
        self._file = (self.dir / "telemetry.jsonl").open("a")

    def write(self, t: Any) -> None:
        """Append one replanning step (a :class:`~lerobot_rl2.inference.planner.StepTelemetry`)."""
        self._steps.append(t)
        for i in range(len(t.branch)):
            self._file.write(json.dumps({
                "episode_batch": self.batch, "env": i, "step": t.step, "branch": t.branch[i],
                "detector_score": t.detector_score[i], "band": t.band[i], "prompt": t.prompt[i],
                "prompt_index": t.prompt_index[i], "sample_index": t.sample_index[i], "spread": t.spread[i],
                "weights": t.extra["weights"][i].tolist() if "weights" in t.extra else [],
            }) + "\n")  # fmt: skip
        self._file.flush()

    def end_batch(self) -> Path | None:
        """Plot the finished episode batch; the next steps belong to a new one."""
        path = None
        if self._steps:
            from lerobot_rl2.evidence.plotting import plot_telemetry

            path = plot_telemetry(self._steps, self.dir / f"episode_batch_{self.batch}.png", self.n_action_steps)
            self.batch += 1
        self._steps = []
        return path

    def close(self) -> None:
        if not self._file.closed:
            self.end_batch()
            self._file.close()
