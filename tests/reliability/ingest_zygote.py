"""A warm ingest worker for the crash drills: loads the real encoders once, then forks one child
per ingest request, so that a test can kill -9 the child at a random point of a real ingest.

Each forked child runs ``pipeline.lifelong.ingest.ingest_demo_files`` (EfficientNet-Lite0 + MiniLM) into a
LanceDB store it opens itself, then exits.  Forking from a warm process makes a kill cost
milliseconds instead of a fresh interpreter's imports and weight loading.  The parent never opens
a store, so no LanceDB runtime thread exists at fork time.

Protocol: one JSON object per line on stdin, one JSON reply per line on stdout.
  {"cmd": "spawn", "uri": ..., "files": [...], "stage": 0, "write_batch": 2} -> {"pid": child}
  {"cmd": "spawn", "task": "train", "uri": ..., "config": RunConfig dict} -> {"pid": child}
      (``pipeline.lifelong.loop.run_lifelong`` on the store, resuming from the run dir's resume.pt)
  {"cmd": "reap", "pid": child} -> {"pid": child, "exit": code or null, "signal": sig or null}
  {"cmd": "quit"}
A child writes ``<uri>.pid<pid>.json`` with its IngestReport figures when it finishes, or
``<uri>.pid<pid>.error`` with the traceback when the ingest raised.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

from models.encoders import get_image_encoder, get_language_encoder  # noqa: E402
from pipeline.lifelong.ingest import ingest_demo_files  # noqa: E402
import pipeline.lifelong.loop  # noqa: E402,F401  (imported before forking, like the encoders)

IMAGE = get_image_encoder("efficientnet-lite0", num_threads=1, batch_size=32)
LANGUAGE = get_language_encoder(num_threads=1, batch_size=32)
# Warm both networks (first calls allocate), so children start encoding at full speed.
IMAGE.encode(np.zeros((2, 128, 128, 3), np.uint8))
LANGUAGE.encode(["warm up"])


def child(request: dict) -> None:
    from store.memory import MemoryStore

    store = MemoryStore.open(request["uri"])
    if request.get("task") == "train":
        from pipeline.core.config import RunConfig
        from pipeline.lifelong.loop import run_lifelong

        run_lifelong(RunConfig.from_dict(request["config"]), store, progress=False)
        return
    report = ingest_demo_files(request["files"], store, IMAGE, LANGUAGE, stage=int(request.get("stage", 0)),
                               seed=int(request.get("seed", 0)), write_batch=int(request.get("write_batch", 8)),
                               progress=False)
    Path(f"{request['uri']}.pid{os.getpid()}.json").write_text(json.dumps({
        "added": report.demos_added, "skipped": report.demos_skipped, "seconds": report.seconds,
        "added_ids": report.added_ids}))


def main() -> None:
    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        request = json.loads(line)
        cmd = request["cmd"]
        if cmd == "quit":
            break
        if cmd == "spawn":
            pid = os.fork()
            if pid == 0:  # the child: ingest, then leave without running the parent's cleanup
                code = 0
                try:
                    child(request)
                except BaseException:  # noqa: BLE001 - reported through the exit code and a file
                    import traceback

                    Path(f"{request['uri']}.pid{os.getpid()}.error").write_text(traceback.format_exc())
                    code = 1
                os._exit(code)
            print(json.dumps({"pid": pid}), flush=True)
        elif cmd == "reap":
            _, status = os.waitpid(int(request["pid"]), 0)
            print(json.dumps({"pid": request["pid"],
                              "exit": os.WEXITSTATUS(status) if os.WIFEXITED(status) else None,
                              "signal": os.WTERMSIG(status) if os.WIFSIGNALED(status) else None}), flush=True)


if __name__ == "__main__":
    main()
