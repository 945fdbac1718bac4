"""OpenVLA adapter on a tiny random Llava: action tokenizer, normalization, sampling, latents, loading."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lerobot_rl2.bases.openvla import ActionNormalizer, ActionTokenizer, OpenVLAAdapter
from lerobot_rl2.bases.tiny import build_tiny_llava

PROMPT = "<image>In: What action should the robot take to {instruction}?\nOut:"
STATS = {"q01": [-0.5] * 6 + [0.0], "q99": [0.5] * 6 + [1.0], "mask": [True] * 6 + [False]}


@pytest.fixture(scope="module")
def llava(tmp_path_factory):
    d = tmp_path_factory.mktemp("llava")
    model, processor = build_tiny_llava(d)
    model.config.norm_stats = {"toy": {"action": STATS}}
    model.save_pretrained(d)
    return d, model, processor


@pytest.fixture(scope="module")
def adapter(llava):
    _, model, processor = llava
    return OpenVLAAdapter(model, processor, ActionNormalizer.from_stats(STATS), prompt_template=PROMPT)


def _images(n, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 255, (32, 32, 3), dtype=np.uint8) for _ in range(n)]


def test_action_tokenizer_uses_last_256_ids_and_round_trips():
    tok = ActionTokenizer(vocab_size=32000)
    a = np.linspace(-1, 1, 1001)
    ids = tok.encode(a)
    assert ids.min() >= 32000 - 256 and ids.max() < 32000
    assert np.abs(tok.decode(ids) - a).max() <= 1.0 / 255 + 1e-9  # within one bin width
    assert tok.encode(np.array([5.0]))[0] == tok.encode(np.array([1.0]))[0]  # clipped


def test_normalizer_round_trip_and_mask():
    n = ActionNormalizer.from_stats(STATS)
    a = np.array([0.25, -0.5, 0.0, 0.1, 0.2, -0.3, 1.0])
    z = n.normalize(a)
    assert z[0] == pytest.approx(0.5) and z[1] == pytest.approx(-1.0) and z[6] == 1.0  # gripper untouched
    np.testing.assert_allclose(n.unnormalize(z), a)


def test_sampling_shapes_ranges_and_determinism(adapter):
    imgs, instr = _images(2), ["pick up the cube", "place the carrot on the plate"]
    s = adapter.sample(imgs, instr, num_samples=6, temperature=1.0, generator_seed=0)
    assert s.actions.shape == s.token_ids.shape == (2, 6, 7) and s.latent.shape == (2, 64)
    low, high = adapter.tokenizer.token_range
    assert s.token_ids.min() >= low and s.token_ids.max() < high
    assert np.all(s.actions[..., :6] >= -0.5) and np.all(s.actions[..., :6] <= 0.5)
    np.testing.assert_allclose(s.actions_norm, adapter.tokenizer.decode(s.token_ids))
    assert len({tuple(r) for r in s.token_ids[0]}) > 1  # temperature 1 gives diverse samples
    again = adapter.sample(imgs, instr, num_samples=6, temperature=1.0, generator_seed=0)
    np.testing.assert_array_equal(again.token_ids, s.token_ids)
    greedy = adapter.sample(imgs, instr, num_samples=3, temperature=0.0)
    assert (greedy.token_ids == greedy.token_ids[:, :1]).all()


def test_latent_is_last_hidden_state_before_action_tokens(adapter, llava):
    _, model, processor = llava
    imgs, instr = _images(2, seed=3), ["pick up the cube", "lift the blue block and put it in the basket"]
    batched = adapter.latent(imgs, instr)
    s = adapter.sample(imgs, instr, num_samples=2, temperature=1.0, generator_seed=1)
    torch.testing.assert_close(s.latent, batched, atol=1e-5, rtol=0)
    for i in range(2):  # each prompt alone, unpadded, through the plain model
        inputs = processor(text=[PROMPT.format(instruction=instr[i])], images=[imgs[i]], return_tensors="pt")
        with torch.no_grad():
            h = model(**inputs, output_hidden_states=True).hidden_states[-1][0, -1]
        torch.testing.assert_close(batched[i], h, atol=1e-5, rtol=0)


def test_from_pretrained_local_dir_matches(llava, adapter):
    d, _, _ = llava
    loaded = OpenVLAAdapter.from_pretrained(str(d), unnorm_key="toy", dtype=torch.float32, prompt_template=PROMPT)
    imgs, instr = _images(1), ["pick up the cube"]
    a = adapter.sample(imgs, instr, 4, generator_seed=5)
    b = loaded.sample(imgs, instr, 4, generator_seed=5)
    np.testing.assert_array_equal(a.token_ids, b.token_ids)
    with pytest.raises(KeyError, match="unnorm_key 'bridge'"):
        OpenVLAAdapter.from_pretrained(str(d), unnorm_key="bridge", dtype=torch.float32)
