"""Commented template cases for ``cdsim init SCENE`` (files in cdsim/scenes/, shipped with the package)."""

from __future__ import annotations

from importlib import resources

#: scene name -> (file, one-line description)
TEMPLATES = {
    "demo": ("demo.toml", "strain-controlled compression of a gas, then simple shear at constant volume"),
    "iso-compression": ("iso_compression.toml", "isotropic compression of a gas to a pressure (stress control)"),
    "biaxial": ("biaxial.toml", "biaxial test: sigma_xx imposed, yy compressed at a strain rate"),
    "simple-shear": ("simple_shear.toml", "compression to p, then simple shear at constant normal stress"),
    "mixed": ("mixed.toml", "creep under an imposed shear stress (off-diagonal stress control)"),
}


def template_text(scene: str) -> str:
    name, _ = TEMPLATES[scene]
    return resources.files("cdsim").joinpath("scenes", name).read_text(encoding="utf-8")
