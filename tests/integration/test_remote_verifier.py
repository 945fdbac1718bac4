"""Remote verifier client against a small RoboMonkey-format server started here on 127.0.0.1."""

from __future__ import annotations

import threading
import time
from http.server import ThreadingHTTPServer

import pytest
import torch
from verifier_server import _Handler

from lerobot_rl2.configuration_rl2 import VerifierConfig
from lerobot_rl2.heads.verifiers import RandomVerifier, RemoteVerifier, RemoteVerifierError, VerifierInput


@pytest.fixture
def server():
    srv = ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    _Handler.behaviour, _Handler.requests = "ok", []
    yield f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()


def _inp(b=2, p=2, s=3):
    actions = torch.rand(b, p, s, 4, 7)
    actions[0, 1, 2, 0, 0] = 0.5  # the best candidate of observation 0
    return VerifierInput(observation={"observation.images.front": torch.rand(b, 3, 8, 8)},
                         prompts=[["pick the cube", "grab the cube"]] * b, actions=actions,
                         actions_norm=actions, latents=torch.zeros(b, p, 4))  # fmt: skip


def test_scores_come_back_in_candidate_order(server):
    v = RemoteVerifier(VerifierConfig(type="remote", remote_url=server))
    inp = _inp()
    scores = v.score(inp)
    assert scores.shape == (2, 2, 3)
    assert scores[0].flatten().argmax() == 1 * 3 + 2
    req = _Handler.requests[0]
    assert req["instruction"] == "pick the cube" and len(req["action"]) == 6 and len(req["action"][0]) == 7
    assert isinstance(req["image"], str) and len(req["image"]) > 20


def test_wrong_number_of_scores_is_a_clear_error(server):
    _Handler.behaviour = "wrong_length"
    v = RemoteVerifier(VerifierConfig(type="remote", remote_url=server))
    with pytest.raises(RemoteVerifierError, match="returned 5 scores for 6 candidates"):
        v.score(_inp())


def test_slow_server_times_out_without_hanging(server):
    _Handler.behaviour = "slow"
    v = RemoteVerifier(VerifierConfig(type="remote", remote_url=server, remote_timeout_s=0.2, remote_retries=1))
    t = time.perf_counter()
    with pytest.raises(RemoteVerifierError, match="unreachable or too slow after 2 tries"):
        v.score(_inp())
    assert time.perf_counter() - t < 5


def test_server_down_is_a_clear_error_or_a_logged_fallback(caplog):
    import socket

    with socket.socket() as sock:  # a port with nobody listening
        sock.bind(("127.0.0.1", 0))
        url = f"http://127.0.0.1:{sock.getsockname()[1]}"
    cfg = VerifierConfig(type="remote", remote_url=url, remote_timeout_s=0.5, remote_retries=0)
    with pytest.raises(RemoteVerifierError, match="Start the server"):
        RemoteVerifier(cfg).score(_inp())
    fallback = RemoteVerifier(cfg, fallback=RandomVerifier(seed=0))
    scores = fallback.score(_inp())
    assert scores.shape == (2, 2, 3)
    assert "falling back to random" in caplog.text
