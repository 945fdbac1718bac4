"""A small RoboMonkey-format verifier server (``POST /process``: ``{"rewards": [...]}``) for the remote verifier's
tests; ``_Handler.behaviour``: ``ok``, ``slow`` (1 s late) or ``wrong_length`` (one score short)."""

from __future__ import annotations

import json
import time
from http.server import BaseHTTPRequestHandler
from typing import ClassVar


class _Handler(BaseHTTPRequestHandler):
    behaviour = "ok"
    requests: ClassVar[list[dict]] = []

    def do_POST(self):
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        _Handler.requests.append(body)
        if self.path != "/process":
            self.send_response(404)
            self.end_headers()
            return
        if _Handler.behaviour == "slow":
            time.sleep(1.0)
        n = len(body["action"])
        rewards = [-abs(a[0] - 0.5) for a in body["action"]]  # prefers first action dim near 0.5
        if _Handler.behaviour == "wrong_length":
            rewards = rewards[:-1]
        out = json.dumps({"rewards": rewards}).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(out)))
        self.end_headers()
        self.wfile.write(out)
        del n

    def log_message(self, *args):
        pass
