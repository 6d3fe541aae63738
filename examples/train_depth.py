"""Generate a small texrelief dataset, then train a tiny depth-from-rgb network on it for a few steps,
reading the shards back with webdataset.

    pip install -e ".[data]"
    python examples/train_depth.py --out /tmp/relief-depth --count 64 --steps 60

The generation step is the same as ``texrelief generate spec.json --out DIR --count N --shard-size 16``
with the spec below; run again, it finds the shards complete and goes straight to training.
"""
import argparse
import json
import os

import torch
import webdataset as wds

from texrelief.data import decode_sample, spec_from_dict
from texrelief.generate import generate

SPEC = {  # small images and maps so that the example runs in a minute on a laptop CPU
    "materials": [{"preset": "stones", "size": 128}, {"preset": "bricks", "size": 128}],
    "grid": 40,
    "camera": {"azimuth": [0, 360], "elevation": [35, 80], "distance": [2.0, 3.0], "fov_y": [40, 50]},
    "image": {"width": 64, "height": 64},
}


def tiny_unet():
    """rgb (B, 3, H, W) -> depth (B, 1, H, W): two strided convs down, two up, one skip."""
    class Net(torch.nn.Module):
        def __init__(self, c=24):
            super().__init__()
            act = torch.nn.ReLU()
            self.inp = torch.nn.Sequential(torch.nn.Conv2d(3, c, 3, padding=1), act)
            self.down = torch.nn.Sequential(torch.nn.Conv2d(c, 2 * c, 3, 2, 1), act,
                                            torch.nn.Conv2d(2 * c, 2 * c, 3, 2, 1), act)
            self.up = torch.nn.Sequential(torch.nn.ConvTranspose2d(2 * c, c, 4, 4), act)
            self.out = torch.nn.Conv2d(2 * c, 1, 3, padding=1)

        def forward(self, x):
            a = self.inp(x)
            return self.out(torch.cat([a, self.up(self.down(a))], 1)) + 2.5  # start near the mean depth

    return Net()


def batches(urls, batch_size, seed):
    """Endless shuffled batches of (rgb, depth, mask) read from the shards."""
    epoch = 0
    while True:
        ds = (wds.WebDataset(urls, shardshuffle=len(urls), seed=seed + epoch, empty_check=False)
              .shuffle(64, seed=seed + epoch)
              .map(decode_sample)
              .map(lambda s: (s["rgb"], s["depth"][None], s["mask"][None]))
              .batched(batch_size, partial=False))
        yield from ds
        epoch += 1


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="relief-depth-data", help="dataset folder (kept and resumed)")
    ap.add_argument("--count", type=int, default=64)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--batch", type=int, default=8)
    args = ap.parse_args()
    torch.manual_seed(0)

    generate(spec_from_dict(SPEC), args.out, count=args.count, shard_size=16)
    with open(os.path.join(args.out, "manifest.json")) as f:
        urls = [os.path.join(args.out, s["file"]) for s in json.load(f)["shards"]]

    net = tiny_unet()
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    first = None
    for step, (rgb, depth, mask) in zip(range(1, args.steps + 1), batches(urls, args.batch, seed=0)):
        pred = net(rgb)
        loss = ((pred - depth).abs() * mask).sum() / mask.sum().clamp(min=1)  # L1 on the drawn pixels
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = first if first is not None else loss.item()
        if step % 10 == 0 or step == 1:
            print(f"step {step:4d}  depth L1 {loss.item():.4f} (world units)")
    print(f"depth L1 went from {first:.4f} to {loss.item():.4f} in {args.steps} steps")


if __name__ == "__main__":
    main()
