"""Recover an unknown height map from renders of it, by gradient descent through texrelief.render.

    python examples/recover_height.py --out /tmp/recover-height

A smooth height map (the "truth") displaces the grid (SCENE.md, "Displacement")
and is shaded with the normals of the displaced grid (``normal = geometry``),
under three point lights, from four views (one above each quadrant of the
square, so that every texel is seen). Starting from a flat map (h = 0.5),
Adam adjusts the height map until its renders match the target renders; the
loss and the height error are printed as they fall, and ``OUT/before.png`` /
``OUT/after.png`` show the true and the initial / recovered height maps, 5 x
their difference, and the target and current renders side by side
(``OUT/heights.npz`` holds the maps). Small images (48 x 48), a 24 x 24 grid
and a 16 x 16 map keep it to about ten seconds on one CPU core. With the
defaults the rms height error falls from 0.168 to 0.0116 in 100 steps, and to
0.0013 with the mean taken off (see the first limitation).

Limitations, honestly:

- Only the shading carries the signal (the albedo is uniform and known, the
  lights and cameras are known and exact): this is photometric stereo through
  a rasterizer. Shading sees slopes, so the height is found up to what slopes
  fix; a constant offset of the whole map only moves the surface up or down
  and changes the images very little, so it converges slowly. The script
  prints the error both as is and with the mean taken off.
- Visibility is not differentiable: which triangle a pixel shows, and where
  the surface's silhouette is, do not move with the gradients. The views look
  nearly straight down so that the relief never hides itself and the surface
  fills every image (the script stops if it does not); grazing views, where
  the relief occludes itself, would give wrong gradients near the occlusion
  edges.
- The map is seen through the grid: the vertices sample the map bilinearly,
  so detail finer than the grid's quads cannot be recovered, and a map much
  finer than the grid is underdetermined (a smoothness prior would be needed).
- The shininess is 16, not the default 256, whose highlights are only a pixel
  or two wide in such small images and so give little signal.
- No noise, exact renderer: the target is rendered by the same function.
  Real photographs would need the material, lights and camera estimated too.
"""
import argparse
import math
import os
import time

import numpy as np
import torch

from texrelief import Cameras, Light, Material, Phong, Scene, render
from texrelief.output import side_by_side, write_png

DTYPE = torch.float32  # float32 is plenty for the optimisation and faster than float64
FOV = 38.0  # with the eyes below, each view covers its quadrant (uv 0.02 .. 0.98 in all) and no more


def smooth_height(n: int, seed: int) -> torch.Tensor:
    """A random periodic smooth height map ``(1, 1, n, n)`` in [0.15, 0.85]."""
    rng = np.random.default_rng(seed)
    y, x = np.meshgrid((np.arange(n) + 0.5) / n, (np.arange(n) + 0.5) / n, indexing="ij")
    h = np.zeros((n, n))
    for fx, fy in [(1, 0), (0, 1), (1, 1), (1, -1), (2, 1)]:
        h += rng.normal() * np.cos(2 * np.pi * (fx * x + fy * y) + rng.uniform(0, 2 * np.pi))
    h = (h - h.min()) / (h.max() - h.min())
    return torch.from_numpy(0.15 + 0.7 * h).to(DTYPE)[None, None]


def scenes(height: torch.Tensor, grid: int, lights) -> list:
    """One scene per light (a Scene holds one set of lights; the views are batched in each render)."""
    mat = Material.from_tensors(albedo=torch.full((3, 1, 1), 0.7, dtype=DTYPE), height=height, dtype=DTYPE)
    phong = Phong(ka=0.15, kd=0.75, ks=0.1, shininess=16)
    return [Scene(material=mat, grid=grid, height_scale=0.25, normal="geometry", lights=(lt,), phong=phong)
            for lt in lights]


def render_all(height, grid, lights, cams) -> torch.Tensor:
    """``(L, B, 3, H, W)``: every light, every view."""
    out = []
    for sc in scenes(height, grid, lights):
        res = render(sc, cams)
        if not bool(res.mask.all()):
            raise RuntimeError("the surface must fill every image (visibility is not differentiable)")
        out.append(res.rgb)
    return torch.stack(out)


def enlarge(a: np.ndarray, size: int) -> np.ndarray:
    """``(h, w)`` or ``(h, w, 3)`` -> about ``(size, size, 3)``, nearest neighbour (texels stay visible)."""
    k = max(1, size // a.shape[0])
    a = np.repeat(np.repeat(a, k, 0), k, 1)
    return a if a.ndim == 3 else a[..., None].repeat(3, 2)


def panel(path, truth, current, target, rendered, size=192):
    """true height | current height | |difference| x 5 | target render | current render (view 0, light 0)."""
    t, c = truth.detach()[0, 0].cpu().numpy(), current.detach()[0, 0].cpu().numpy()
    imgs = [enlarge(t, size), enlarge(c, size), enlarge(np.clip(5 * np.abs(c - t), 0, 1), size)]
    imgs += [enlarge(x.permute(1, 2, 0).detach().cpu().numpy(), size) for x in (target[0, 0], rendered[0, 0])]
    write_png(path, side_by_side(imgs))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="recover_height_out", help="folder for before.png, after.png, heights.npz")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--lr", type=float, default=0.08)
    ap.add_argument("--grid", type=int, default=24)
    ap.add_argument("--map", type=int, default=16, help="height map size (texels per side)")
    ap.add_argument("--size", type=int, default=48, help="image width and height")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (the tensors are small: one thread is as fast, and several spin-wait "
                         "for each other, 5x slower on a busy machine)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    os.makedirs(args.out, exist_ok=True)
    torch.manual_seed(args.seed)

    truth = smooth_height(args.map, args.seed)
    # three lights around the surface, low enough to shade the slopes; two views from above
    lights = [Light(position=(1.6 * math.cos(a), 1.2, 1.6 * math.sin(a))) for a in (0.3, 2.4, 4.5)]
    # four views from above, one per quadrant of the square, so that every texel is seen and the surface
    # fills every image (see FOV)
    quads = torch.tensor([[sx, 0.0, sz] for sx in (-0.5, 0.5) for sz in (-0.5, 0.5)], dtype=DTYPE)
    eyes = quads * torch.tensor([1.3, 0.0, 1.3], dtype=DTYPE) + torch.tensor([0.0, 1.5, 0.0], dtype=DTYPE)
    cams = Cameras.look_at(eyes, quads, (0.0, 0.0, -1.0), fov_y=FOV, width=args.size, height=args.size, dtype=DTYPE)
    with torch.no_grad():
        target = render_all(truth, args.grid, lights, cams)

    # h = sigmoid(theta): stays in (0, 1); theta = 0 is the flat map h = 0.5
    theta = torch.zeros_like(truth, requires_grad=True)
    opt = torch.optim.Adam([theta], lr=args.lr)

    def errors(h):
        d = (h - truth).detach()
        return float(d.pow(2).mean().sqrt()), float((d - d.mean()).pow(2).mean().sqrt())

    with torch.no_grad():
        h0 = torch.sigmoid(theta)
        panel(os.path.join(args.out, "before.png"), truth, h0, target, render_all(h0, args.grid, lights, cams))
    t0 = time.perf_counter()
    print(f"{'step':>5} {'loss':>10} {'height rmse':>12} {'(mean off)':>11}")
    for step in range(args.steps + 1):
        h = torch.sigmoid(theta)
        loss = (render_all(h, args.grid, lights, cams) - target).pow(2).mean()
        if step % 10 == 0 or step == args.steps:
            e, e0 = errors(h)
            print(f"{step:5d} {loss.item():10.3e} {e:12.4f} {e0:11.4f}", flush=True)
        if step == args.steps:
            break
        opt.zero_grad()
        loss.backward()
        opt.step()
    print(f"{args.steps} steps in {time.perf_counter() - t0:.1f} s")

    with torch.no_grad():
        h = torch.sigmoid(theta)
        panel(os.path.join(args.out, "after.png"), truth, h, target, render_all(h, args.grid, lights, cams))
    np.savez(os.path.join(args.out, "heights.npz"), truth=truth[0, 0].numpy(), recovered=h[0, 0].numpy())
    print(f"wrote {args.out}/before.png and after.png (true height | current height | 5 x error | target | "
          f"render) and heights.npz")


if __name__ == "__main__":
    main()
