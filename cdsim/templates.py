"""Commented template cases for ``cdsim init SCENE`` (files in cdsim/scenes/, shipped with the package)."""

from __future__ import annotations

from importlib import resources

#: scene name -> (file, one-line description)
TEMPLATES = {
    "demo": ("demo.toml", "256 disks compressed to 10 kPa (stress control), then sheared at constant sigma_yy "
                          "to gamma = 1, past a Lees-Edwards remap: mu* ~ 0.27, dilation"),
    "iso-compression": ("iso_compression.toml", "isotropic compression of a gas to a pressure (stress control)"),
    "biaxial": ("biaxial.toml", "biaxial test: sigma_xx imposed, yy compressed at a strain rate"),
    "simple-shear": ("simple_shear.toml", "compression to p, then simple shear at constant normal stress"),
    "mixed": ("mixed.toml", "creep under an imposed shear stress (off-diagonal stress control)"),
    "iso-compression-3d": ("iso_compression_3d.toml",
                           "3D: isotropic compression of a gas of spheres to a pressure (six components)"),
    "triaxial-3d": ("triaxial_3d.toml", "3D: true triaxial test, sigma_xx = sigma_yy held, zz shortened by 20 %"),
    "simple-shear-3d": ("simple_shear_3d.toml", "3D: compression, then simple shear in xy at constant sigma_yy"),
    "jamming-3d": ("jamming_3d.toml", "3D: frictionless jamming of a gas compressed by stress control"),
    "walls-lateral-stress": ("walls_lateral_stress.toml", "walls in y, lateral stress through h_xx (seed §5), "
                                                          "then the top wall slides"),
    "plane-shear": ("plane_shear.toml", "plane shear between rough walls at constant normal stress (I ~ 1e-2)"),
    "plane-shear-3d": ("plane_shear_3d.toml", "3D: plane shear of spheres between rough walls (normal to z)"),
}


def template_text(scene: str) -> str:
    name, _ = TEMPLATES[scene]
    return resources.files("cdsim").joinpath("scenes", name).read_text(encoding="utf-8")
