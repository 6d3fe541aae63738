"""Pictures of the features beyond the report: anti-aliasing, mipmapped filtering, self-shadowing.

    python examples/beyond.py --out docs

writes ``aa_staircase.png`` (1 vs 16 samples, zoomed 4x), ``filtering.png`` (a grazing view of the
bricks: bilinear, trilinear, anisotropic) and ``shadows.png`` (relief parallax and displacement, without
and with self-shadowing, light low on the horizon).
"""
import argparse
import os

import numpy as np
import torch

from texrelief import Cameras, Light, Material, Parallax, Scene, render
from texrelief.output import side_by_side, to_uint8, write_png
from texrelief.scene import Shadows


def rgb(res, i=0):
    return res.rgb[i].permute(1, 2, 0).cpu().numpy()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    os.makedirs(args.out, exist_ok=True)
    bricks = Material.preset("bricks")
    stones = Material.preset("stones")

    # 1. anti-aliasing: the border of the stones at 96x96, crops zoomed 4x (nearest) to show the staircase
    cam = Cameras.look_at((1.6, 1.6, 2.4), (0.0, 0.0, 0.0), width=96, height=96)
    panels = []
    for s in (1, 16):
        img = to_uint8(rgb(render(Scene(material=stones, samples=s), cam)))
        crop = img[8:56, 0:48]
        panels.append(np.kron(crop, np.ones((4, 4, 1), np.uint8)))
    write_png(os.path.join(args.out, "aa_staircase.png"), side_by_side(panels))

    # 2. filtering at a grazing angle (flat bricks with their normal map, 1 sample per pixel)
    cam = Cameras.look_at((0.0, 0.3, 2.0), (0.0, 0.0, -0.2), fov_y=40, width=256, height=160)
    light = (Light(position=(0.0, 2.0, 1.0)),)
    panels = [rgb(render(Scene(material=bricks, displace=False, lights=light, filtering=f), cam))
              for f in ("bilinear", "trilinear", "anisotropic")]
    write_png(os.path.join(args.out, "filtering.png"), side_by_side(panels))

    # 3. self-shadowing with a low light, relief parallax and displaced geometry
    cam = Cameras.look_at((0.0, 2.2, 1.6), (0.0, 0.0, 0.1), width=256, height=256)
    light = (Light(position=(3.0, 0.35, -0.5)),)
    panels = []
    for kw in ({"parallax": Parallax(mode="relief")}, {}):
        for on in (False, True):
            sc = Scene(material=stones, lights=light, shadows=Shadows(enabled=on, softness=0.5), **kw)
            panels.append(rgb(render(sc, cam)))
    write_png(os.path.join(args.out, "shadows.png"), side_by_side(panels))
    print("wrote", ", ".join(os.path.join(args.out, f) for f in ("aa_staircase.png", "filtering.png", "shadows.png")))


if __name__ == "__main__":
    main()
