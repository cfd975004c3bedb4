"""Render one frame of a `cdsim export --format gsd` trajectory with OVITO's Python module, offscreen.

    python -m cdsim export RUN --format gsd -o RUN/ovito --frames last
    python scripts/ovito_render.py RUN/ovito/trajectory.gsd --out picture.png [--frame -1] [--json]

What it does is what a user does in OVITO's GUI (File > Load File, then the visual elements):

- ``ovito.io.import_file`` reads the GSD file with OVITO's own GSD reader. That reader already maps
  ``particles/diameter`` to the ``Radius`` property (diameter / 2), so the grains are drawn at their true
  size; the script checks this against the file (read with ``gsd.hoomd``) and, should a reader ever not
  set ``Radius``, sets it from the diameter itself (``radius_source`` in the ``--json`` report);
- the simulation cell (the triclinic box; 2D: a parallelogram) is drawn as black lines;
- the contacts are the GSD bonds (OVITO draws a bond across the periodic boundary as two halves, by the
  minimum image): coloured by the bond property ``normal_force`` (a ``ColorCodingModifier`` with a colour
  legend; N/m in 2D, per unit thickness, N in 3D), their width growing with the force (the per-bond
  ``Width`` property: 0.15 <R> at zero force, 0.8 <R> from 3 <f_n> up);
- the grains: light blue, 2D flat disks (``Circle`` shape), 3D shaded spheres, translucent
  (``--transparency``, 0.5 in 2D, 0.6 in 3D): the bonds run between the centres, inside the grains;
- rendered by the software ``TachyonRenderer`` (no OpenGL, no display needed) through a ``Viewport``:
  2D top view, 3D perspective from an oblique direction.

Rendering needs a Vulkan loader even with Tachyon (OVITO 3.17 composes the frame through Vulkan): without
``libvulkan.so.1`` ``render_image`` fails with "Could not initialize the Vulkan graphics backend". Either
``apt install libvulkan1 mesa-vulkan-drivers`` (Mesa's lavapipe, a CPU driver), or unpack these two Debian
packages without installing them and point the loader at them:

    apt-get download libvulkan1 mesa-vulkan-drivers && for d in *.deb; do dpkg-deb -x $d vk; done
    sed "s#/usr/lib#$PWD/vk/usr/lib#" vk/usr/share/vulkan/icd.d/lvp_icd.x86_64.json > lvp_icd.json
    export LD_LIBRARY_PATH=$PWD/vk/usr/lib/x86_64-linux-gnu VK_ICD_FILENAMES=$PWD/lvp_icd.json

Widths are in scene units (metres): with OVITO's default bond width (0.4, ten times a 2 cm cell) the
Tachyon render of these runs did not finish in minutes; the widths above, fractions of the mean grain
radius, render in seconds (2D) to a few minutes (3D, translucent spheres, 2 busy cores).

``--frame`` is the GSD frame (0-based, negative from the end; default the last). ``--json`` prints one line
``OVITO_RENDER {...}`` with what was read and drawn.
"""

import argparse
import json
import os
import sys

import numpy as np

FORCE_UNIT = {2: "N/m", 3: "N"}


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("gsd", help="trajectory.gsd written by `cdsim export --format gsd` (or its folder)")
    p.add_argument("--frame", type=int, default=-1, help="GSD frame index, default -1 = last")
    p.add_argument("--out", default=None, help="PNG to write (default next to the GSD file, ovito_<k>.png)")
    p.add_argument("--size", default="1280x960", help="image size WxH in pixels")
    p.add_argument("--transparency", type=float, default=None,
                   help="grain transparency, 0 opaque .. 1 invisible (default 0.5 in 2D, 0.6 in 3D)")
    p.add_argument("--json", action="store_true", help="print an OVITO_RENDER {...} line")
    return p.parse_args(argv)


def main(argv):
    args = parse_args(argv)
    path = args.gsd
    if os.path.isdir(path):
        path = os.path.join(path, "trajectory.gsd")
    if not os.path.isfile(path):
        sys.exit(f"ovito_render: {path} does not exist")
    w, h = (int(v) for v in args.size.lower().split("x"))

    from ovito.io import import_file
    from ovito.modifiers import ColorCodingModifier
    from ovito.qt_compat import QtCore
    from ovito.vis import ColorLegendOverlay, ParticlesVis, TachyonRenderer, TextLabelOverlay, Viewport

    pipeline = import_file(os.path.abspath(path))
    n_frames = pipeline.source.num_frames
    k = args.frame
    if not -n_frames <= k < n_frames:
        sys.exit(f"ovito_render: --frame {k} out of range, the file has {n_frames} frames")
    k %= n_frames
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(path)), f"ovito_{k:06d}.png")

    # the file's own diameters, read independently, to check (or, if needed, set) OVITO's Radius
    import gsd.hoomd

    with gsd.hoomd.open(path) as traj:
        diameter = np.asarray(traj[k].particles.diameter, dtype=float)

    data0 = pipeline.compute(k)
    if "Radius" in data0.particles:
        radius_source = "OVITO's GSD reader (Radius = diameter / 2)"
    else:
        radius_source = "set by this script from particles/diameter"

        def set_radius(frame, data):
            data.particles_.create_property("Radius", data=0.5 * diameter)

        pipeline.modifiers.append(set_radius)
    data0 = pipeline.compute(k)
    radius = np.asarray(data0.particles["Radius"], dtype=float)
    radius_err = float(np.max(np.abs(radius - 0.5 * diameter)))
    dim = 2 if data0.cell.is2D else 3
    r_mean = float(radius.mean())
    bonds = data0.particles.bonds
    n_bonds = bonds.count if bonds is not None else 0
    fn = np.asarray(bonds["normal_force"], dtype=float) if n_bonds else np.zeros(0)
    fn_mean = float(fn.mean()) if n_bonds else 0.0
    fn_max = float(fn.max()) if n_bonds else 0.0

    # bond width: 0.15 <R> at zero force, growing linearly to 0.8 <R> at 3 <f_n> and above
    if n_bonds:
        f_ref = 3.0 * fn_mean if fn_mean > 0 else 1.0

        def bond_width(frame, data):
            f = np.asarray(data.particles.bonds["normal_force"], dtype=float)
            wdt = r_mean * (0.15 + 0.65 * np.minimum(f / f_ref, 1.0))
            data.particles_.bonds_.create_property("Width", data=wdt)

        pipeline.modifiers.append(bond_width)
        coding = ColorCodingModifier(operate_on="bonds", property="normal_force",
                                     gradient=ColorCodingModifier.Viridis(), start_value=0.0, end_value=fn_max)
        pipeline.modifiers.append(coding)
    transparency = args.transparency if args.transparency is not None else (0.5 if dim == 2 else 0.6)

    def grain_look(frame, data):   # light blue, translucent (per-particle Color and Transparency)
        n = data.particles.count
        data.particles_.create_property("Color", data=np.tile([0.55, 0.65, 0.85], (n, 1)))
        data.particles_.create_property("Transparency", data=np.full(n, transparency))

    pipeline.modifiers.append(grain_look)

    data = pipeline.compute(k)
    pvis = data.particles.vis
    # 2D: flat disks (a Circle lies in the plane z = 0, so the bonds through the centres show through it)
    pvis.shape = ParticlesVis.Shape.Circle if dim == 2 else ParticlesVis.Shape.Sphere
    if n_bonds:
        bvis = data.particles.bonds.vis
        bvis.coloring_mode = bvis.ColoringMode.Uniform  # the colour coding's colours, not the particles'
        bvis.shading = bvis.Shading.Flat if dim == 2 else bvis.Shading.Normal
    cvis = data.cell.vis
    cvis.enabled = True
    cvis.render_cell = True
    cvis.rendering_color = (0.0, 0.0, 0.0)
    cvis.line_width = 0.12 * r_mean
    pipeline.add_to_scene()

    if dim == 2:
        vp = Viewport(type=Viewport.Type.Top)
    else:
        vp = Viewport(type=Viewport.Type.Perspective, camera_dir=(-0.75, 1.0, -0.55), camera_up=(0, 0, 1),
                      fov=np.radians(30.0))
    vp.zoom_all(size=(w, h))
    vp.fov *= 1.1   # a margin for the labels

    attrs = data.attributes
    title = TextLabelOverlay(
        text=f"OVITO: run frame {attrs.get('cdsim/frame', k)}, t = {attrs.get('cdsim/time', float('nan')):.5g} s, "
             f"{data.particles.count} grains, {n_bonds} contacts",
        alignment=QtCore.Qt.AlignmentFlag.AlignTop | QtCore.Qt.AlignmentFlag.AlignLeft,
        offset_x=0.01, offset_y=-0.01, font_size=0.025, text_color=(0, 0, 0))
    vp.overlays.append(title)
    if n_bonds:
        legend = ColorLegendOverlay(modifier=coding, title=f"f_n [{FORCE_UNIT[dim]}]",
                                    alignment=QtCore.Qt.AlignmentFlag.AlignRight | QtCore.Qt.AlignmentFlag.AlignVCenter,
                                    orientation=QtCore.Qt.Orientation.Vertical,
                                    legend_size=0.5, font_size=0.06, offset_x=-0.01, text_color=(0, 0, 0),
                                    # (a leading space: else a leading "0" gets clipped)
                                    label1=f" {fn_max:.3g}", label2=" 0")
        note = TextLabelOverlay(
            text="grains: radius = GSD diameter / 2;  contacts = GSD bonds, colour = normal force f_n, "
                 "width grows with f_n",
            alignment=QtCore.Qt.AlignmentFlag.AlignTop | QtCore.Qt.AlignmentFlag.AlignLeft,
            offset_x=0.01, offset_y=-0.05, font_size=0.018, text_color=(0, 0, 0))
        vp.overlays.append(note)
        vp.overlays.append(legend)
    renderer = TachyonRenderer(antialiasing_samples=8)
    try:
        vp.render_image(size=(w, h), filename=out, background=(1.0, 1.0, 1.0), renderer=renderer)
    except RuntimeError as e:
        if "Vulkan" in str(e):
            sys.exit("ovito_render: OVITO found no Vulkan driver (needed even for Tachyon): see this script's "
                     "docstring (apt install libvulkan1 mesa-vulkan-drivers, or VK_ICD_FILENAMES)\n"
                     + str(e).split("\n")[0])
        raise
    pipeline.remove_from_scene()

    report = {
        "file": out, "gsd": os.path.abspath(path), "frame": k, "frames": n_frames, "dimension": dim,
        "particles": data.particles.count, "bonds": n_bonds, "radius_source": radius_source,
        "radius_minus_half_diameter_max": radius_err, "r_mean": r_mean,
        "cell": np.asarray(data.cell[...]).tolist(), "is2D": bool(data.cell.is2D),
        "normal_force_mean": fn_mean, "normal_force_max": fn_max, "renderer": "TachyonRenderer",
    }
    print(f"ovito_render: wrote {out} (frame {k}, {data.particles.count} grains, {n_bonds} contacts, "
          f"radius from {radius_source})")
    if args.json:
        print("OVITO_RENDER " + json.dumps(report))


if __name__ == "__main__":
    main(sys.argv[1:])
