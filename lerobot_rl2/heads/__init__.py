"""The three RL² heads on VLA latents and their calibration: steering (:mod:`.qam`, :mod:`.cql`), failure
detector (:mod:`.detector`, :mod:`.conformal`, :mod:`.detector_training`), verifiers (:mod:`.verifiers`,
:mod:`.contrastive`); :mod:`.calibration` is the learned state stored next to the weights."""

from __future__ import annotations

from lerobot_rl2.configuration_rl2 import SteeringConfig
from lerobot_rl2.heads.cql import CQLSteeringHead
from lerobot_rl2.heads.qam import SteeringHead


def make_steering_head(cfg: SteeringConfig, obs_dim: int) -> SteeringHead | CQLSteeringHead:
    """The steering head for ``--policy.steering.algo``: ``qam`` / ``bc`` (flow) or ``cql`` (Gaussian actor)."""
    return CQLSteeringHead(cfg, obs_dim) if cfg.algo == "cql" else SteeringHead(cfg, obs_dim)
