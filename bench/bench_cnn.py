"""The CNN encoder's forward and backward on Atari frames: NCHW against channels-last input.

``CNNEncoder.forward`` feeds its convolutions channels-last tensors; this times one
forward + backward of the Nature torso and its FC layer on a batch of 84x84x4 uint8 frames both
ways, trials interleaved, one torch thread. Results go to ``bench/results/cnn_encoder.json``::

    python bench/bench_cnn.py --batch 256 --trials 7
"""

from __future__ import annotations

import argparse
import os
import time

import torch
from _common import write_record

from hdtsil.nets.encoders import CNNEncoder


def step(enc: CNNEncoder, frames: torch.Tensor, channels_last: bool) -> float:
    """Seconds of one forward + backward (parameters' gradients) of the encoder's layers."""
    t = time.perf_counter()
    x = frames.float() / 255.0
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    enc.fc(enc.convs(x)).sum().backward()
    return time.perf_counter() - t


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--trials", type=int, default=7)
    p.add_argument("--out", default="bench/results/cnn_encoder.json")
    args = p.parse_args()
    torch.set_num_threads(1)
    load_before = os.getloadavg()
    enc = CNNEncoder((4, 84, 84), 512, "nature")
    frames = torch.randint(0, 256, (args.batch, 4, 84, 84), dtype=torch.uint8)
    for cl in (False, True):  # warm-up
        step(enc, frames, cl)
    times: dict[str, list[float]] = {"nchw": [], "channels_last": []}
    for _ in range(args.trials):
        times["nchw"].append(step(enc, frames, False))
        times["channels_last"].append(step(enc, frames, True))
    results = [
        {
            "input": k,
            "batch": args.batch,
            "trial_s": [round(v, 4) for v in vs],
            "best_s": round(min(vs), 4),
            "median_s": round(sorted(vs)[len(vs) // 2], 4),
        }
        for k, vs in times.items()
    ]
    speedup = results[0]["median_s"] / results[1]["median_s"]
    write_record(
        args.out,
        "CNN encoder forward + backward, Nature torso, 84x84x4 frames, one torch thread",
        results,
        load_before,
        median_speedup_channels_last=round(speedup, 3),
    )


if __name__ == "__main__":
    main()
