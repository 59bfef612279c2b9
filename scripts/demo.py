"""The README's first command: build the tiny offline model, serve it, score a frame.

It starts `tadpole serve` on the tiny random-weight model as a real process, waits for it to
be SERVING, scores a rendered-looking frame with `tadpole score --server`, and stops it.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image


def main() -> int:
    tadpole = [sys.executable, "-m", "tadpole"]
    work = Path(tempfile.mkdtemp(prefix="tadpole-demo-"))
    model = work / "tiny-sd"
    subprocess.run([*tadpole, "make-tiny-model", str(model)], check=True)
    frame = np.zeros((480, 480, 3), np.uint8)
    frame[:240] = (110, 160, 230)  # sky
    frame[240:] = (70, 140, 60)  # grass
    frame[150:400, 220:260] = (200, 170, 150)  # a figure
    Image.fromarray(frame).save(work / "frame.png")
    port_file = work / "port"
    server = subprocess.Popen(
        [
            *tadpole,
            "serve",
            "--scorer",
            "diffusion",
            "--model",
            str(model),
            "--port",
            "0",
            "--port-file",
            str(port_file),
        ]
    )
    try:
        while not port_file.exists():
            if server.poll() is not None:
                return 1
            time.sleep(0.1)
        port = int(port_file.read_text())
        subprocess.run(
            [
                *tadpole,
                "score",
                "--prompt",
                "a person standing",
                str(work / "frame.png"),
                "--server",
                f"127.0.0.1:{port}",
            ],
            check=True,
        )
    finally:
        server.terminate()
        server.wait(30)
    print(f"demo files in {work}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
