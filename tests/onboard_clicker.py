"""A scripted user for robot.onboard's annotator page: watches for the PATH.request.json files the onboarding writes
while a page waits, and answers each through the page itself (GET /api/state, POST /api/save) with the pixel that
`answer(request)` gives (None: saved without the asked keypoint)."""
from __future__ import annotations

import json
import threading
import urllib.request
from collections.abc import Callable
from pathlib import Path


class PageClicker:
    """Answer every `*.request.json` under `folder` in a background thread; `answered` lists the requests."""

    def __init__(self, folder: Path, answer: Callable[[dict], list[float] | None]) -> None:
        self.folder, self.answer = Path(folder), answer
        self.answered: list[dict] = []
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> "PageClicker":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(5)

    def _run(self) -> None:
        done: set[str] = set()
        while not self._stop.wait(0.2):
            for f in sorted(self.folder.glob("*.request.json")):
                try:
                    req = json.loads(f.read_text())
                except (OSError, ValueError):
                    continue  # gone, or answered meanwhile
                if req["answer"] in done:
                    continue
                done.add(req["answer"])
                try:
                    self._click(req)
                except Exception as e:  # reported by the test, never a hang
                    self.errors.append(f"{f.name}: {e!r}")

    def _click(self, req: dict) -> None:
        with urllib.request.urlopen(req["url"].rstrip("/") + "/api/state", timeout=10) as r:
            state = json.loads(r.read())
        names, kps = list(state["names"]), [list(map(float, k)) for k in state["keypoints"]]
        uv = self.answer(req)
        if uv is not None:
            names.append(req["keypoint"])
            kps.append([float(uv[0]), float(uv[1])])
        body = json.dumps({"names": names, "keypoints": kps}).encode()
        url = req["url"].rstrip("/") + "/api/save"
        post = urllib.request.Request(url, body, {"Content-Type": "application/json"}, method="POST")
        with urllib.request.urlopen(post, timeout=10) as r:
            r.read()
        self.answered.append({**req, "clicked": None if uv is None else [float(uv[0]), float(uv[1])]})
