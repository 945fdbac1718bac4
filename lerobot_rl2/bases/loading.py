"""Loading the frozen base VLA that RL² wraps — with the checks LeRobot leaves out.

LeRobot's ``PI0Policy`` / ``PI05Policy.from_pretrained`` print "Returning model without loading pretrained
weights" and hand back a *random* model when ``model.safetensors`` cannot be found, and swallow shape
mismatches the same way. :func:`load_base_policy` therefore

1. resolves the base reference (local directory, or Hub repo id + revision) to a local directory and
   fails with a clear error naming the path when ``config.json`` or ``model.safetensors`` is missing;
2. loads it with the base class's own ``from_pretrained`` (re-applying tiny-base sizes when the directory
   carries ``rl2_tiny_vla.json``, see :mod:`lerobot_rl2.bases.tiny`);
3. verifies, tensor by tensor, that the weights in the file are the weights in the model;
4. freezes it (``requires_grad_(False)``, ``eval()``).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
from pathlib import Path

import torch
from huggingface_hub.constants import CONFIG_NAME, SAFETENSORS_SINGLE_FILE
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME, POLICY_PREPROCESSOR_DEFAULT_NAME
from safetensors import safe_open

from lerobot_rl2.bases.tiny import TINY_SPEC_FILENAME, TinyVLASpec, tiny_pi_sizes

logger = logging.getLogger(__name__)

SAFETENSORS_INDEX = "model.safetensors.index.json"
LEROBOT = "lerobot"  # a LeRobot policy checkpoint (pi0 / pi05 / smolvla ...)
OPENVLA = "openvla"  # an autoregressive transformers VLA with OpenVLA-style norm_stats
PREPROCESSOR_FILE = f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json"
POSTPROCESSOR_FILE = f"{POLICY_POSTPROCESSOR_DEFAULT_NAME}.json"


class BaseCheckpointError(FileNotFoundError):
    """The base VLA checkpoint named by ``--policy.base_policy_path`` cannot be used."""


def resolve_base_dir(path_or_repo: str | Path, revision: str | None = None) -> Path:
    """Return a local directory holding the base checkpoint; download it from the Hub if given a repo id.

    Raises :class:`BaseCheckpointError` naming the path if it is missing, unreadable or incomplete.
    """
    if not path_or_repo:
        raise BaseCheckpointError(
            "No base VLA given: set --policy.base_policy_path=<local dir or Hub repo id> "
            "(e.g. lerobot/pi0_base, or a directory written by lerobot-train / make_tiny_base)."
        )
    p = Path(path_or_repo).expanduser()
    looks_local = p.exists() or str(path_or_repo).startswith((".", "/", "~")) or str(path_or_repo).count("/") > 1
    if looks_local:
        if not p.is_dir():
            raise BaseCheckpointError(f"Base VLA path {str(p)!r} does not exist or is not a directory.")
        local = p
    else:
        from huggingface_hub import snapshot_download

        try:
            local = Path(
                snapshot_download(
                    repo_id=str(path_or_repo),
                    revision=revision,
                    # *.py: OpenVLA's remote code (modeling_prismatic.py, ...)
                    allow_patterns=[
                        "*.json",
                        "*.safetensors",
                        "*.model",
                        "*.txt",
                        "*.jinja",
                        "*.py",
                        "tokenizer*/*",
                        "vlm/*",
                    ],
                )
            )
        except Exception as e:  # network down, offline mode, unknown repo, gated repo
            raise BaseCheckpointError(
                f"Could not fetch base VLA {str(path_or_repo)!r} (revision {revision or 'main'}) from the Hugging Face "
                f"Hub: {type(e).__name__}: {e}. Pass a local directory instead, or pre-download it with "
                f"`huggingface-cli download {path_or_repo}`."
            ) from e
    for name in (CONFIG_NAME, SAFETENSORS_SINGLE_FILE):
        f = local / name
        if name == SAFETENSORS_SINGLE_FILE and not f.is_file() and (local / SAFETENSORS_INDEX).is_file():
            f = local / SAFETENSORS_INDEX  # sharded transformers checkpoint (OpenVLA-7b)
        if not f.is_file():
            raise BaseCheckpointError(
                f"Base VLA checkpoint {str(local)!r} has no {name}; refusing to continue (LeRobot would silently "
                "use random weights). Point --policy.base_policy_path at a saved policy directory."
            )
        if not os.access(f, os.R_OK):
            raise BaseCheckpointError(f"Base VLA file {str(f)!r} is not readable.")
    return local


def _sizes_context(base_dir: Path):
    spec = TinyVLASpec.load(base_dir) if (base_dir / TINY_SPEC_FILENAME).is_file() else None
    if spec is not None and spec.kind in ("pi0", "pi05"):
        return tiny_pi_sizes(spec)
    return contextlib.nullcontext()


class _KeyName(str):
    """A key that survives ``value.clone()`` in pi0's key-renaming code (we rename keys, not tensors)."""

    def clone(self) -> _KeyName:
        return self


def check_safetensors(path: str | Path, what: str) -> None:
    """Raise :class:`BaseCheckpointError` naming ``path`` unless it is a whole safetensors file: a readable header,
    and as many bytes as the header's tensors need (a truncated download or copy has fewer)."""
    import struct

    path = Path(path)
    size = path.stat().st_size
    try:
        with path.open("rb") as fh:
            (n,) = struct.unpack("<Q", fh.read(8))
            if n > size - 8:
                raise ValueError(f"its header claims {n} bytes and the file has {size}")
            header = json.loads(fh.read(n))
        end = max((t["data_offsets"][1] for k, t in header.items() if k != "__metadata__"), default=0)
    except (ValueError, KeyError, TypeError, struct.error) as e:
        raise BaseCheckpointError(f"{what} {str(path)!r} is not a readable safetensors file ({e}): the checkpoint is "
                                  "corrupt or was not fully written; save or download it again") from None  # fmt: skip
    if size < 8 + n + end:
        raise BaseCheckpointError(f"{what} {str(path)!r} is truncated: {size} bytes, its header needs {8 + n + end}; "
                                  "it was not fully written or downloaded: save or download it again")  # fmt: skip


def verify_weights_loaded(policy: PreTrainedPolicy, weights_file: Path) -> None:
    """Check that every tensor of ``weights_file`` was loaded into ``policy`` unchanged, and that every
    parameter of ``policy`` came from the file. Raises :class:`BaseCheckpointError` otherwise."""
    state = policy.state_dict()
    with safe_open(str(weights_file), framework="pt", device="cpu") as f:
        keys = list(f.keys())
        if hasattr(policy, "_fix_pytorch_state_dict_keys"):  # pi0/pi05 rename openpi-style keys on load
            renamed = policy._fix_pytorch_state_dict_keys({k: _KeyName(k) for k in keys}, policy.config)
            mapping = {new: str(old) for new, old in renamed.items()}
        else:
            mapping = {k: k for k in keys}
        loaded_ptrs = set()
        mismatched = []
        for new_key, old_key in mapping.items():
            model_key = new_key if new_key in state else f"model.{new_key}"
            if model_key not in state:
                mismatched.append(f"{old_key} (not in model)")
                continue
            t = f.get_tensor(old_key)
            m = state[model_key]
            if t.shape != m.shape or not torch.equal(t.to(m.dtype), m.detach().cpu()):
                mismatched.append(f"{old_key} (shape {tuple(t.shape)} vs model {tuple(m.shape)})")
            loaded_ptrs.add(m.data_ptr())
    # compare storage pointers, not names: tied weights (lm_head / embed_tokens) are saved under one name
    missing = sorted(n for n, p in policy.named_parameters() if p.data_ptr() not in loaded_ptrs)
    if mismatched or missing:
        detail = "; ".join((mismatched + [f"{k} (missing from file)" for k in missing])[:5])
        raise BaseCheckpointError(
            f"Base VLA weights in {str(weights_file)!r} did not load into {type(policy).__name__}: "
            f"{len(mismatched)} mismatched, {len(missing)} missing parameters, e.g. {detail}. The checkpoint and "
            "its config.json disagree (a tiny base needs its rl2_tiny_vla.json next to config.json)."
        )


def base_kind(base_dir: Path) -> str:
    """:data:`LEROBOT` for a LeRobot policy checkpoint (``"type"`` in config.json), :data:`OPENVLA` for a
    ``transformers`` model whose config carries OpenVLA's ``norm_stats``; a clear error for anything else."""
    try:
        raw = read_json(base_dir / CONFIG_NAME)
    except (OSError, ValueError) as e:
        raise BaseCheckpointError(f"Cannot read {str(base_dir / CONFIG_NAME)!r}: {e}") from e
    if "type" in raw:
        return LEROBOT
    if "model_type" in raw and raw.get("norm_stats"):
        return OPENVLA
    raise BaseCheckpointError(
        f'{str(base_dir)!r} is neither a LeRobot policy checkpoint (config.json has no "type") nor an OpenVLA-style '
        'model (config.json has no "norm_stats": the per-dataset action statistics OpenVLA un-normalizes with). '
        "Point --policy.base_policy_path at a pi0 / pi05 / smolvla checkpoint or an OpenVLA (fine-tune)."
    )


def load_base_config(path_or_repo: str | Path, revision: str | None = None) -> tuple[PreTrainedConfig, Path]:
    """Read the base's ``config.json`` (any registered LeRobot policy type). Returns (config, local dir)."""
    base_dir = resolve_base_dir(path_or_repo, revision)
    if base_kind(base_dir) == OPENVLA:
        raise BaseCheckpointError(
            f"{str(base_dir)!r} is an OpenVLA-style (autoregressive transformers) checkpoint, not a LeRobot policy: "
            "RL2Policy loads it itself (--policy.base_policy_path). To train heads on it, compute latents on the fly "
            "with --policy.latent_source=base instead of rl2-extract-latents."
        )
    try:
        cfg = PreTrainedConfig.from_pretrained(base_dir)
    except Exception as e:
        raise BaseCheckpointError(
            f"Cannot parse {str(base_dir / CONFIG_NAME)!r} as a LeRobot policy config: {e}"
        ) from e
    if cfg.type == "rl2":
        raise BaseCheckpointError(
            f"{str(base_dir)!r} is an rl2 checkpoint, not a base VLA. Use it with --policy.path, and set "
            "--policy.base_policy_path to the VLA it wraps."
        )
    return cfg, base_dir


def load_base_policy(
    path_or_repo: str | Path, revision: str | None = None, device: str | None = None, dtype: str = "auto"
) -> tuple[PreTrainedPolicy, Path]:
    """Load the frozen base VLA. Returns ``(policy, local_dir)``; the policy is in eval mode with
    ``requires_grad=False`` everywhere and its weights verified against the checkpoint file. ``dtype``: see
    ``RL2Config.base_dtype``."""
    from lerobot.policies.factory import get_policy_class

    cfg, base_dir = load_base_config(path_or_repo, revision)
    if device is not None:
        cfg.device = device
    if dtype != "auto" and hasattr(cfg, "dtype"):  # pi0 / pi0.5: LeRobot converts its selected params itself
        cfg.dtype = dtype
    policy_cls = get_policy_class(cfg.type)
    check_safetensors(base_dir / SAFETENSORS_SINGLE_FILE, "Base VLA weights")
    with _sizes_context(base_dir):
        policy = policy_cls.from_pretrained(str(base_dir), config=cfg)
    verify_weights_loaded(policy, base_dir / SAFETENSORS_SINGLE_FILE)
    if dtype != "auto" and not hasattr(cfg, "dtype"):  # SmolVLA: its VLM, as LeRobot loads one; the expert fp32
        policy.model.vlm_with_expert.vlm.to(torch.bfloat16 if dtype == "bfloat16" else torch.float32)
    policy.requires_grad_(False)
    policy.eval()
    return policy, base_dir


def load_base_processors(base_dir: Path):
    """The base's own saved pre/post-processor pipelines (tokenizer, normalization stats, prompt format):
    a frozen base must see exactly what it was trained with."""
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.processor.converters import (
        batch_to_transition,
        policy_action_to_transition,
        transition_to_batch,
        transition_to_policy_action,
    )

    for name in (PREPROCESSOR_FILE, POSTPROCESSOR_FILE):
        if not (base_dir / name).is_file():
            raise BaseCheckpointError(
                f"Base VLA checkpoint {str(base_dir)!r} has no {name}. Save the base's processors next to its "
                "weights (lerobot-train does this; so does make_tiny_base)."
            )
    pre = PolicyProcessorPipeline.from_pretrained(
        base_dir, config_filename=PREPROCESSOR_FILE, to_transition=batch_to_transition, to_output=transition_to_batch
    )
    post = PolicyProcessorPipeline.from_pretrained(
        base_dir,
        config_filename=POSTPROCESSOR_FILE,
        to_transition=policy_action_to_transition,
        to_output=transition_to_policy_action,
    )
    return pre, post


def read_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())


FINGERPRINT_BLOCKS = 64  # 4 KiB blocks read per weights file, evenly spaced


def weights_fingerprint(base_dir: Path) -> str:
    """A short fingerprint of the base's weights: each ``*.safetensors`` file's header (tensor names, shapes,
    dtypes, offsets), size and 64 evenly spaced 4 KiB blocks of its data. It reads ~256 KiB per file, so it costs
    nothing at a 7B size, and two checkpoints of one architecture (a fine-tune) differ in it."""
    import hashlib
    import struct

    h = hashlib.sha256()
    files = sorted(Path(base_dir).glob("*.safetensors"))
    if not files:
        raise BaseCheckpointError(f"Base VLA checkpoint {str(base_dir)!r} has no *.safetensors weights")
    for f in files:
        size = f.stat().st_size
        h.update(f.name.encode() + size.to_bytes(8, "little"))
        with f.open("rb") as fh:
            (header_len,) = struct.unpack("<Q", fh.read(8))
            h.update(fh.read(min(header_len, size)))
            for k in range(FINGERPRINT_BLOCKS):
                fh.seek(k * max(size - 4096, 0) // max(FINGERPRINT_BLOCKS - 1, 1))
                h.update(fh.read(4096))
    return h.hexdigest()[:16]


def safetensors_parts(path: Path) -> dict[str, tuple[bytes, memoryview]]:
    """Each tensor of a safetensors file: its dtype and shape (JSON) and its raw bytes, read without a framework (the
    format: an 8-byte little-endian header size, a JSON header of data offsets, the data)."""
    raw = memoryview(path.read_bytes())
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(bytes(raw[8 : 8 + n]))
    header.pop("__metadata__", None)
    data = raw[8 + n :]
    return {name: (json.dumps([t["dtype"], t["shape"]]).encode(), data[t["data_offsets"][0] : t["data_offsets"][1]])
            for name, t in header.items()}  # fmt: skip
