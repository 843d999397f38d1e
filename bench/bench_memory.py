"""Memory over a long run: the default recording played forwards and backwards (ping-pong, so the
scope motion stays smooth) for 10 minutes of video (15000 frames at 25 fps) through the whole
pipeline. Reports resident memory at 1 and 10 minutes of video. Writes
bench/results/bench_memory.json.

Run alone: python -m bench.bench_memory [minutes]
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import psutil

from engine.config import Config
from engine.slam.pipeline import Engine
from engine.types import Frame
from frontends.runner import Runner
from frontends.sources.registry import open_source

ROOT = Path(__file__).resolve().parents[1]


class PingPongSource:
    """Replays a stereo source forwards then backwards for n_frames (JPEG-cached, 97 % quality)."""

    mode = "stereo"
    dropped = 0

    def __init__(self, inner, n_frames: int, fps: float = 25.0):
        self.calibration = inner.calibration
        self.n = n_frames
        self.fps = fps
        enc = [cv2.IMWRITE_JPEG_QUALITY, 97]
        self.cache = [
            (cv2.imencode(".jpg", f.image, enc)[1], cv2.imencode(".jpg", f.right, enc)[1])
            for f in inner
        ]

    def __len__(self) -> int:
        return self.n

    def ground_truth(self):
        return None

    def __iter__(self) -> Iterator[Frame]:
        m = len(self.cache)
        for i in range(self.n):
            k = i % (2 * m - 2)
            j = k if k < m else 2 * m - 2 - k
            left, right = (cv2.imdecode(b, cv2.IMREAD_COLOR) for b in self.cache[j])
            yield Frame(index=i, timestamp=i / self.fps, image=left, right=right)


def main(out_dir: Path | None = None, minutes: float = 10.0) -> dict:
    """Run the long ping-pong session and write bench_memory.json."""
    out_dir = Path(out_dir or ROOT / "bench" / "results")
    n = int(minutes * 60 * 25)
    src = PingPongSource(open_source(None), n)
    cfg = Config.load(None, "stereo")
    engine = Engine(cfg, src.calibration)
    proc = psutil.Process()
    marks = {}
    t0 = time.perf_counter()

    class Probe:  # a sink that samples the resident memory once a video minute
        def __getattr__(self, name):
            return lambda *a, **k: None

        def on_frame(self, frame, result):
            if (frame.index + 1) % 1500 == 0:
                marks[f"{(frame.index + 1) / 1500:.0f} min"] = {
                    "rss_mb": round(proc.memory_info().rss / 2**20, 1),
                    "wall_s": round(time.perf_counter() - t0, 1),
                }

    with tempfile.TemporaryDirectory() as tmp:
        run = Runner(
            engine,
            src,
            Path(tmp),
            cfg,
            sink=Probe(),
            progress=sys.stderr.isatty(),
            save_keyframes=False,
        ).run()
        res = {
            "video_minutes": minutes,
            "frames": run.frames,
            "keyframes": run.keyframes,
            "tracking_losses": run.tracking_losses,
            "wall_s": round(run.wall_s, 1),
            "fps": round(run.frames / run.wall_s, 2),
            "rss_by_video_minute": marks,
            "tsdf_blocks": engine.mapper.tsdf.n_blocks,
            "landmarks_held": len(engine.map.positions),
            "pose_graph_window": len(engine.graph.window),
            "peak_rss_mb": round(psutil.Process().memory_info().rss / 2**20, 1),
        }
    first = marks.get("1 min", {}).get("rss_mb")
    last = marks.get(f"{minutes:.0f} min", {}).get("rss_mb")
    res["growth_mb_1_to_end"] = None if first is None or last is None else round(last - first, 1)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "bench_memory.json").write_text(json.dumps(res, indent=2))
    print(
        f"memory: {res['rss_by_video_minute']} ; {res['fps']} fps over {run.frames} frames, "
        f"{run.tracking_losses} tracking losses"
    )
    return res


if __name__ == "__main__":
    main(minutes=float(sys.argv[1]) if len(sys.argv) > 1 else 10.0)
