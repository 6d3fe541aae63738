"""texrelief in 25 lines: a relief-mapped brick wall seen from 8 cameras in one call."""
import torch

from texrelief import Cameras, Material, Parallax, Scene, render
from texrelief.output import contact_sheet, write_png

device = "cuda" if torch.cuda.is_available() else "cpu"

# A built-in material: albedo, height, normal and AO maps generated in torch.
bricks = Material.preset("bricks", device=device)

# Flat surface with relief parallax mapping (displacement is off with parallax).
scene = Scene(material=bricks, parallax=Parallax(mode="relief", layers=32))

# Eight views around the surface, 256x256 each.
cams = Cameras.orbit(8, elevation=35.0, distance=3.0, width=256, height=256, device=device)

res = render(scene, cams)  # rgb (8,3,256,256), depth, normal, uv, mask, ...
print("rgb", tuple(res.rgb.shape), "covered", f"{res.mask.float().mean():.0%}")

sheet = contact_sheet(list(res.rgb.permute(0, 2, 3, 1).cpu().numpy()))
write_png("minimal.png", sheet)
print("wrote minimal.png")
