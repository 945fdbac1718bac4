"""Import of the official RL² / QAM release (``rl2-vla/rl2-vla-qam-bridge``) into our steering head.

The release is a pickled Flax agent (``rl2_vla_qam_bridge_500k.pkl``: ``{"agent": state_dict}``) plus the
training ``flags.json``. QAM's networks are Flax ``MLP`` stacks — ``Dense → gelu(tanh) → LayerNorm`` per
hidden layer, a final ``Dense`` — held in a ``ModuleDict`` as ``modules_<name>``; the critic ensemble is
``nn.vmap``-ed, so its kernels carry a leading ensemble axis. :mod:`lerobot_rl2.heads.qam` uses the same
layer order and numerics, so the conversion is exact:

=========================  ==========================
QAM module                 rl2 steering head
=========================  ==========================
``modules_critic``         ``critic``
``modules_target_critic``  ``target_critic``
``modules_actor_slow``     ``prior`` (f_β)
``modules_target_actor_slow``  ``target_prior``
``modules_actor_fast``     ``actor`` (f_θ, deployed)
=========================  ==========================

Flax ``Dense`` kernels are (in, out); ``nn.Linear`` weights are (out, in). Sizes (latent dim, H·A, width,
depth, ensemble size) are read from the arrays; ``horizon_length`` and the agent's ``inv_temp``,
``flow_steps``, ``discount``, ``rho``, ``tau`` from ``flags.json`` when present.
"""

from __future__ import annotations

import pickle
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lerobot_rl2.configuration_rl2 import SteeringConfig

QAM_TO_RL2 = {
    "modules_critic": "critic",
    "modules_target_critic": "target_critic",
    "modules_actor_slow": "prior",
    "modules_target_actor_slow": "target_prior",
    "modules_actor_fast": "actor",
}


def load_qam_pickle(path: str | Path) -> dict[str, Any]:
    """Unpickle a QAM checkpoint. Arrays saved from JAX need ``jax`` installed to unpickle."""
    if not Path(path).is_file():
        raise FileNotFoundError(f"--pickle={path} does not exist: give the QAM checkpoint file (params_<step>.pkl)")
    try:
        with open(path, "rb") as f:
            return pickle.load(f)
    except ModuleNotFoundError as e:
        raise ModuleNotFoundError(
            f"{path} holds {e.name} objects; install it to read the checkpoint (`pip install jax`)."
        ) from e
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError) as e:
        raise ValueError(f"{path} is not a QAM checkpoint pickle ({type(e).__name__}: {e}): give the params_<step>.pkl "
                         "that QAM's training script saves") from None  # fmt: skip


def find_params(tree: Any) -> dict[str, Any]:
    """The ``{modules_critic: ..., modules_actor_fast: ...}`` dict, wherever it sits in the agent state."""
    if isinstance(tree, dict):
        if "modules_critic" in tree and "modules_actor_fast" in tree:
            return tree
        for v in tree.values():
            found = find_params(v)
            if found:
                return found
    return {}


def _dense_stack(module: dict[str, Any]) -> tuple[list[dict[str, np.ndarray]], list[dict[str, np.ndarray]]]:
    """Dense_i and LayerNorm_i params (as numpy), in order, from a (possibly nested) Flax MLP dict."""
    node = module
    while isinstance(node, dict) and not any(k.startswith("Dense_") for k in node):
        subs = [v for v in node.values() if isinstance(v, dict)]
        if len(subs) != 1:
            raise ValueError(f"cannot find the Dense layers of a QAM module (keys {sorted(node)})")
        node = subs[0]

    def ordered(prefix: str) -> list[dict[str, np.ndarray]]:
        keys = sorted((k for k in node if re.fullmatch(rf"{prefix}_\d+", k)), key=lambda k: int(k.split("_")[1]))
        return [{n: np.asarray(a, dtype=np.float32) for n, a in node[k].items()} for k in keys]

    return ordered("Dense"), ordered("LayerNorm")


def infer_steering_config(params: dict[str, Any], flags: dict[str, Any] | None = None) -> tuple[SteeringConfig, int]:
    """SteeringConfig matching the checkpoint's shapes (and flags), plus the latent (observation) dim."""
    flags = flags or {}
    agent = flags.get("agent", flags)
    critic_dense, critic_ln = _dense_stack(params["modules_critic"])
    actor_dense, _ = _dense_stack(params["modules_actor_fast"])
    act_dim = actor_dense[-1]["kernel"].shape[-1]
    obs_dim = actor_dense[0]["kernel"].shape[0] - act_dim - 1
    k = critic_dense[0]["kernel"].shape[0]
    horizon = int(flags.get("horizon_length", agent.get("horizon_length", 1)))
    if act_dim % horizon:
        raise ValueError(f"QAM action dim {act_dim} is not a multiple of horizon_length={horizon}")
    cfg = SteeringConfig(
        algo="qam",
        horizon=horizon,
        action_dims=act_dim // horizon,
        hidden_dim=actor_dense[0]["kernel"].shape[-1],
        num_layers=len(actor_dense) - 1,
        num_critics=k,
        critic_layer_norm=bool(critic_ln),
        discount=float(agent.get("discount", 0.99)),
        target_tau=float(agent.get("tau", 0.005)),
        pessimism=float(agent.get("rho", 0.5)),
        flow_steps=int(agent.get("flow_steps", 10)),
        inv_temperature=float(agent.get("inv_temp", 0.1)),
        action_clip=1.0,  # QAM clips actions to [-1, 1] (bound-normalized data)
    )
    if len(critic_dense) - 1 != cfg.num_layers or critic_dense[0]["kernel"].shape[-1] != cfg.hidden_dim:
        raise ValueError("QAM critic and actor sizes differ; the rl2 head uses one width/depth for both")
    return cfg, obs_dim


def convert_qam_params(params: dict[str, Any]) -> dict[str, torch.Tensor]:
    """State dict of :class:`~lerobot_rl2.heads.qam.SteeringHead` (keys without the ``steering.`` prefix)."""
    out: dict[str, torch.Tensor] = {}
    for qam_name, ours in QAM_TO_RL2.items():
        if qam_name not in params:
            raise KeyError(f"QAM checkpoint lacks {qam_name}")
        dense, ln = _dense_stack(params[qam_name])
        t = torch.from_numpy
        if ours in ("critic", "target_critic"):
            for i, d in enumerate(dense[:-1]):
                out[f"{ours}.hidden.{i}.weight"] = t(d["kernel"])
                out[f"{ours}.hidden.{i}.bias"] = t(d["bias"])[:, None, :]
            for i, n in enumerate(ln):
                out[f"{ours}.norm_scale.{i}"] = t(n["scale"])[:, None, :]
                out[f"{ours}.norm_bias.{i}"] = t(n["bias"])[:, None, :]
            if not ln:  # no LayerNorm in the checkpoint: identity affine (unused when layer_norm=False)
                for i, d in enumerate(dense[:-1]):
                    h = d["kernel"].shape[-1]
                    out[f"{ours}.norm_scale.{i}"] = torch.ones(d["kernel"].shape[0], 1, h)
                    out[f"{ours}.norm_bias.{i}"] = torch.zeros(d["kernel"].shape[0], 1, h)
            out[f"{ours}.out.weight"] = t(dense[-1]["kernel"])
            out[f"{ours}.out.bias"] = t(dense[-1]["bias"])[:, None, :]
        else:
            for i, d in enumerate(dense):
                out[f"{ours}.mlp.net.{3 * i}.weight"] = t(d["kernel"]).T.contiguous()
                out[f"{ours}.mlp.net.{3 * i}.bias"] = t(d["bias"])
    return out
