"""Render one snapshot of a cdsim run with ParaView (pvpython): grains, force chains, cell.

    xvfb-run -a -s "-screen 0 1280x1024x24 -noreset" pvpython scripts/pv_render.py RUN [--step K] [--out PNG]

RUN is a run folder (its snapshots.xdmf is opened with ParaView's own reader, by default the one
OpenDataFile picks, Xdmf3ReaderS in 5.11) or the .xdmf file itself. The picture:

- grains: the particle block (block 0) glyphed with filled 2D circles scaled by the ``radius`` array
  (the glyph source is a circle of diameter 1, so ScaleFactor = 2 makes the glyph radius the grain
  radius), coloured by |velocity| (the fluctuating velocity);
- force chains: the contact block (block 1), threshold ``particle_i >= 0`` (hides the placeholder line of
  a frame without contacts), then tubes whose radius is proportional to ``normal_force``
  (the largest force gets ``--chain-width`` times the mean grain radius); each contact is a short segment
  from a grain centre to its neighbour's periodic image, so chains stick out of the cell by at most a
  grain, never cross it; a legend in the lower left corner says which tube radius means which force
  (``force_legend``: N/m in 2D, the force per unit thickness of the disks; N in 3D);
- the cell: its edges (block 2) as thick black lines;
- walls (runs with ``[walls]``, block 3): the two planes, translucent grey quadrilaterals in 3D, thick grey
  lines in 2D (the grains glued to a rough wall are ordinary grains of block 0, moving with it).

3D runs (detected from the cell block: 8 corners instead of 4) are drawn in perspective from an oblique
camera (``--azimuth``, ``--elevation``, z up): the grains as shaded spheres of their true radius (same
glyph: sphere of radius 0.5 scaled by 2 ``radius``), translucent by default (``--sphere-opacity``, 0.35 in
3D) so that the force chains inside the sample show, the chains as shaded dark tubes with the same radius
rule (``--chain-width`` 0.3 by default), the 12 cell edges as lines. ``--sphere-opacity 1`` draws
opaque spheres (the sample's surface).
2D rendering is unchanged.

Blocks are picked by index among the leaves of the reader's output (0 particles, 1 contacts, 2 cell): the
readers name and nest them differently (Xdmf3ReaderS puts the three grids in one multipiece).
``--step K`` is the snapshot (ParaView time-step) index, 0-based; negative counts from the end; default
the last one. ``--json`` prints one line ``PV_RENDER {...}`` with what was drawn (counts, extents).
"""

import argparse
import builtins
import json
import os
import sys

#: force unit of ``normal_force`` by dimension (2D: disks of unit thickness, force per unit thickness)
FORCE_UNIT = {2: "N/m", 3: "N"}


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", help="run folder (or its snapshots.xdmf)")
    p.add_argument("--step", type=int, default=-1, help="snapshot index (ParaView time step), default -1 = last")
    p.add_argument("--out", default=None, help="PNG to write (default RUN/render_<K>.png)")
    p.add_argument("--reader", default="auto", help="auto (OpenDataFile), Xdmf3ReaderS, Xdmf3ReaderT or XDMFReader")
    p.add_argument("--size", default="1300x1100", help="image size WxH in pixels (the right 12 %% hold the colour bar)")
    p.add_argument("--chain-width", type=float, default=None,
                   help="largest tube radius, in mean grain radii (default 0.5 in 2D, 0.3 in 3D)")
    p.add_argument("--chain-ref", type=float, default=3.0,
                   help="tube radius = chain-width * <R> * f_n / (chain-ref * <f_n>), capped at chain-width * <R>; "
                        "0: proportional to f_n / max f_n, no cap (default 3)")
    p.add_argument("--colormap", default="Cool to Warm")
    p.add_argument("--sphere-opacity", type=float, default=None,
                   help="opacity of the grains (default 1 in 2D, 0.35 in 3D so that the chains inside show)")
    p.add_argument("--azimuth", type=float, default=-55.0,
                   help="3D: camera azimuth in degrees about z, from the -y axis towards +x (default -55)")
    p.add_argument("--elevation", type=float, default=22.0,
                   help="3D: camera elevation in degrees above the xy plane (default 22)")
    p.add_argument("--json", action="store_true", help="print a PV_RENDER {...} line with what was drawn")
    return p.parse_args(argv)


LEAF_SCRIPT = """
import vtk
inp = self.GetInputDataObject(0, 0)
out = self.GetOutputDataObject(0)
k = {k}
if inp.IsA("vtkDataObjectTree"):
    it = inp.NewTreeIterator()
    it.VisitOnlyLeavesOn()
    it.SkipEmptyNodesOff()
    it.InitTraversal()
    i = 0
    while not it.IsDoneWithTraversal():
        if i == k:
            obj = it.GetCurrentDataObject()
            if obj is not None:
                out.ShallowCopy(obj)
            break
        i += 1
        it.GoToNextItem()
elif k == 0:
    out.ShallowCopy(inp)
"""


def leaf(simple, source, k):
    """The k-th leaf block of a composite source (by position, not by name)."""
    pf = simple.ProgrammableFilter(Input=source)
    pf.OutputDataSetType = "vtkUnstructuredGrid"
    pf.Script = LEAF_SCRIPT.format(k=int(k))
    pf.CopyArrays = 0
    return pf


def open_reader(simple, path, name):
    if name == "auto":
        r = simple.OpenDataFile(path)
        if r is None:
            sys.exit(f"pv_render: ParaView found no reader for {path}")
        return r
    ctor = getattr(simple, name)
    return ctor(FileNames=[path]) if name == "XDMFReader" else ctor(FileName=[path])


def array_range(proxy, where, name, comp=-1):
    info = proxy.GetDataInformation()
    fd = info.GetPointDataInformation() if where == "POINTS" else info.GetCellDataInformation()
    ai = fd.GetArrayInformation(name)
    return None if ai is None else ai.GetComponentRange(comp)


def _num(x: float) -> str:
    return format(float(x), ".3g")


def force_legend(f_ref: float, rmax_tube: float, fn_mean: float, fn_max: float, chain_ref: float,
                 chain_width: float, dim: int) -> list[str]:
    """The force-chain legend: which tube radius means which normal force (SI; 2D forces per unit thickness).

    The tube radius is ``rmax_tube * f_n / f_ref``, capped at ``rmax_tube`` (``chain_width`` mean radii) for
    f_n >= f_ref = ``chain_ref`` x <f_n> (``chain_ref`` 0: f_ref is the largest force, no cap reached)."""
    u = FORCE_UNIT[dim]
    ref = f"{_num(chain_ref)} <f_n>" if chain_ref > 0 else "the largest f_n"
    lines = [f"force chains: tube radius proportional to the normal force f_n [{u}]",
             f"  f_n >= {_num(f_ref)} {u} ({ref}): radius {_num(chain_width)} <R> = {_num(rmax_tube)} m",
             "  " + ",  ".join(f"f_n = {_num(f_ref * a)} {u}: {_num(rmax_tube * a)} m" for a in (0.5, 0.25)),
             f"  <f_n> = {_num(fn_mean)} {u}, largest {_num(fn_max)} {u}"
             + (" (per unit thickness)" if dim == 2 else "")]
    return lines


def main(argv):
    args = parse_args(argv)
    path = args.run
    if os.path.isdir(path):
        path = os.path.join(path, "snapshots.xdmf")
    if not os.path.isfile(path):
        sys.exit(f"pv_render: {path} does not exist")
    run_dir = os.path.dirname(os.path.abspath(path))
    import paraview.simple as simple

    reader = open_reader(simple, os.path.abspath(path), args.reader)
    reader.UpdatePipelineInformation()
    tv = reader.TimestepValues
    times = list(tv) if hasattr(tv, "__len__") else ([tv] if tv is not None else [0.0])
    n = len(times)
    k = args.step
    if not -n <= k < n:
        sys.exit(f"pv_render: --step {k} out of range, the series has {n} snapshots (0..{n - 1})")
    k = k % n
    t = times[k]
    out = args.out or os.path.join(run_dir, f"render_{k:06d}.png")
    w, h = (int(v) for v in args.size.lower().split("x"))

    view = simple.CreateView("RenderView")
    view.ViewSize = [w, h]
    view.Background = [1.0, 1.0, 1.0]
    try:
        view.UseColorPaletteForBackground = 0
    except AttributeError:
        pass
    view.OrientationAxesVisibility = 0
    view.CameraParallelProjection = 1
    view.ViewTime = t
    simple.SetActiveView(view)
    # (pvpython's __main__ may see numpy_interface's max/min: builtins.max is used below on purpose)

    particles = leaf(simple, reader, 0)
    contacts = leaf(simple, reader, 1)
    cell = leaf(simple, reader, 2)
    for s in (particles, contacts, cell):
        s.UpdatePipeline(t)
    three_d = cell.GetDataInformation().GetNumberOfPoints() == 8   # 2D cells have 4 corners
    opacity = args.sphere_opacity if args.sphere_opacity is not None else (0.35 if three_d else 1.0)
    chain_width = args.chain_width if args.chain_width is not None else (0.3 if three_d else 0.5)
    pinfo = particles.GetDataInformation()
    n_particles = pinfo.GetNumberOfPoints()
    rr = array_range(particles, "POINTS", "radius", 0)
    if n_particles == 0 or rr is None:
        sys.exit("pv_render: block 0 has no particles with a 'radius' array")
    from paraview import servermanager

    pdata = servermanager.Fetch(particles)
    import numpy as np
    from vtk.util.numpy_support import vtk_to_numpy

    radius = vtk_to_numpy(pdata.GetPointData().GetArray("radius"))
    xyz = vtk_to_numpy(pdata.GetPoints().GetData())
    r_mean = float(radius.mean())
    r_max = float(radius.max())

    # --- grains: filled circles of the grain's radius, coloured by |v|
    glyph = simple.Glyph(Input=particles, GlyphType="Sphere")
    glyph.GlyphType.Radius = 0.5     # the default; ScaleFactor 2 then makes the glyph radius = radius
    glyph.GlyphType.ThetaResolution = 24 if three_d else 48
    glyph.GlyphType.PhiResolution = 17 if three_d else 9   # odd: a latitude ring on the equator, exact outline
    glyph.OrientationArray = ["POINTS", "No orientation array"]
    glyph.ScaleArray = ["POINTS", "radius"]
    glyph.ScaleFactor = 2.0
    glyph.GlyphMode = "All Points"
    glyph.UpdatePipeline(t)
    gd = simple.Show(glyph, view)
    if three_d:
        gd.Ambient, gd.Diffuse, gd.Specular = 0.25, 0.8, 0.15  # shaded spheres
    else:
        gd.Ambient, gd.Diffuse, gd.Specular = 1.0, 0.0, 0.0   # flat colour: a sphere seen along z is a disk
    if opacity < 1.0:
        gd.Opacity = opacity
    simple.ColorBy(gd, ("POINTS", "velocity", "Magnitude"))
    lut = simple.GetColorTransferFunction("velocity")
    lut.ApplyPreset(args.colormap, True)
    vr = array_range(particles, "POINTS", "velocity", -1)
    if vr is not None and vr[1] > vr[0]:
        lut.RescaleTransferFunction(0.0, vr[1])
    gd.SetScalarBarVisibility(view, True)
    bar = simple.GetScalarBar(lut, view)
    bar.Title = "fluctuating speed [m/s]"   # |v|, v = dr/dt - L r (the snapshot's velocity)
    bar.WindowLocation = "Any Location"
    bar.Orientation = "Vertical"
    bar.Position = [0.89, 0.25]
    bar.ScalarBarLength = 0.5
    bar.ComponentTitle = ""
    bar.TitleColor = [0, 0, 0]
    bar.LabelColor = [0, 0, 0]
    bar.RangeLabelFormat = "%-#.3g"

    # --- force chains: contacts with particle_i >= 0, tube radius proportional to normal_force
    thr = simple.Threshold(Input=contacts)
    thr.Scalars = ["CELLS", "particle_i"]
    thr.LowerThreshold = 0
    thr.UpperThreshold = 2 ** 62
    thr.ThresholdMethod = "Between"
    thr.UpdatePipeline(t)
    n_shown = thr.GetDataInformation().GetNumberOfCells()
    n_block = contacts.GetDataInformation().GetNumberOfCells()
    fr = array_range(thr, "CELLS", "normal_force", 0) if n_shown else None
    max_len = 0.0
    legend = []
    if n_shown and fr is not None and fr[1] > 0:
        calc = simple.Calculator(Input=thr)
        calc.AttributeType = "Cell Data"
        calc.ResultArrayName = "tube_radius"
        # proportional to normal_force up to --chain-ref times the mean force, constant above it
        fn_mean = float(np.mean(vtk_to_numpy(servermanager.Fetch(thr).GetCellData().GetArray("normal_force"))))
        f_ref = fn_mean * args.chain_ref if args.chain_ref > 0 else fr[1]
        rmax_tube = chain_width * r_mean
        calc.Function = f"min(normal_force * {rmax_tube / f_ref!r}, {rmax_tube!r})"
        legend = force_legend(f_ref, rmax_tube, fn_mean, fr[1], args.chain_ref, chain_width, 3 if three_d else 2)
        ld = simple.Show(simple.Text(Text="\n".join(legend)), view)
        ld.Color = [0, 0, 0]
        ld.FontSize = 13
        ld.Justification = "Left"
        ld.WindowLocation = "Lower Left Corner"
        c2p = simple.CellDatatoPointData(Input=calc)
        up = simple.Transform(Input=simple.ExtractSurface(Input=c2p))  # Tube wants polydata
        up.Transform = "Transform"
        up.Transform.Translate = [0.0, 0.0, 0.0 if three_d else 1.5 * r_max]  # 2D: above the grains (spheres)
        tube = simple.Tube(Input=up)
        tube.Scalars = ["POINTS", "tube_radius"]
        tube.VaryRadius = "By Absolute Scalar"
        tube.Radius = 1.0
        tube.NumberofSides = 10
        tube.Capping = 1
        td = simple.Show(tube, view)
        td.ColorArrayName = ["POINTS", ""]
        if three_d:   # shaded dark tubes: their depth shows
            td.AmbientColor = td.DiffuseColor = [0.12, 0.12, 0.12]
            td.Ambient, td.Diffuse, td.Specular = 0.3, 0.7, 0.3
        else:
            td.AmbientColor = td.DiffuseColor = [0.0, 0.0, 0.0]
            td.Ambient, td.Diffuse, td.Specular = 1.0, 0.0, 0.0
        cdata = servermanager.Fetch(thr)
        pts = vtk_to_numpy(cdata.GetPoints().GetData())
        seg = pts[1::2] - pts[0::2] if len(pts) >= 2 else np.zeros((0, 3))
        max_len = float(np.linalg.norm(seg, axis=1).max()) if len(seg) else 0.0

    # --- walls (runs with [walls]: block 3): the planes, translucent grey (3D) or thick grey lines (2D)
    walls = leaf(simple, reader, 3)
    walls.UpdatePipeline(t)
    n_wall_cells = walls.GetDataInformation().GetNumberOfCells()
    def show_lifted(source, colour, width):
        """source shown in one colour, lifted above the disks in 2D so that it is never hidden."""
        lift = simple.Transform(Input=source)
        lift.Transform = "Transform"
        lift.Transform.Translate = [0.0, 0.0, 0.0 if three_d else 2.0 * r_max]
        rep = simple.Show(lift, view)
        rep.ColorArrayName = ["POINTS", ""]
        rep.AmbientColor = rep.DiffuseColor = colour
        rep.LineWidth = width
        rep.RenderLinesAsTubes = 1
        return rep

    if n_wall_cells:
        wd = show_lifted(walls, [0.45, 0.45, 0.5], 6.0)
        if three_d:
            wd.Opacity = 0.45

    # --- cell edges
    show_lifted(cell, [0.0, 0.0, 0.0], 2.0 if three_d else 3.0)

    title = simple.Text(Text=f"{os.path.basename(run_dir)}  snapshot {k}  t = {t:.5g} s  "
                             f"{n_particles} grains, {n_shown} contacts")
    tdp = simple.Show(title, view)
    tdp.Color = [0, 0, 0]
    tdp.FontSize = 14
    tdp.WindowLocation = "Upper Center"

    simple.Render(view)  # the first render resets the camera: set ours after it
    b = glyph.GetDataInformation().GetBounds()
    if three_d:
        # perspective, z up, from the azimuth / elevation; the distance frames the bounding sphere of the
        # glyphs in the 88 % of the width left of the colour bar
        import math

        view.CameraParallelProjection = 0
        view.CameraViewAngle = 30.0
        centre = [0.5 * (b[0] + b[1]), 0.5 * (b[2] + b[3]), 0.5 * (b[4] + b[5])]
        bound_r = 0.5 * math.sqrt((b[1] - b[0]) ** 2 + (b[3] - b[2]) ** 2 + (b[5] - b[4]) ** 2)
        az, el = math.radians(args.azimuth), math.radians(args.elevation)
        direction = [math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el)]
        half = math.radians(15.0)   # half the vertical view angle
        half_w = math.atan(math.tan(half) * 0.86 * w / h)
        dist = 1.02 * bound_r / math.sin(builtins.min(half, half_w))
        # shift the focal point right in the image (towards the colour bar's opposite side)
        right = [math.cos(az), math.sin(az), 0.0]
        shift = 0.06 * w / h * 2.0 * dist * math.tan(half)
        focal = [centre[k] + shift * right[k] for k in range(3)]
        view.CameraFocalPoint = focal
        view.CameraPosition = [focal[k] + dist * direction[k] for k in range(3)]
        view.CameraViewUp = [0.0, 0.0, 1.0]
    else:
        # camera along -z, framing the grains (which stick out of the cell by at most a radius)
        cx, cy = 0.5 * (b[0] + b[1]), 0.5 * (b[2] + b[3])
        scale = 0.55 * builtins.max(b[3] - b[2], (b[1] - b[0]) * h / (0.86 * w))
        if legend:   # leave a band at the bottom to the force legend
            scale /= 0.88
            cy -= 0.12 * scale
        cx += 0.06 * w / h * 2.0 * scale   # and the right side to the colour bar
        view.CameraFocalPoint = [cx, cy, 0.0]
        view.CameraPosition = [cx, cy, 10.0 * builtins.max(b[1] - b[0], b[3] - b[2])]
        view.CameraViewUp = [0.0, 1.0, 0.0]
        view.CameraParallelScale = scale
        view.CameraParallelProjection = 1
    simple.Render(view)
    simple.SaveScreenshot(out, view, ImageResolution=[w, h])
    gb = glyph.GetDataInformation().GetBounds()
    axes = 3 if three_d else 2
    expected = []
    for a in range(axes):   # the extent of the disks / spheres (2D: x and y only)
        expected += [float((xyz[:, a] - radius).min()), float((xyz[:, a] + radius).max())]
    report = {
        "file": out, "reader": reader.GetXMLName(), "snapshot": k, "time": t, "snapshots": n,
        "dimension": 3 if three_d else 2, "cell_edges": cell.GetDataInformation().GetNumberOfCells(),
        "particles": n_particles, "contacts_in_block": n_block, "contacts_shown": n_shown, "walls": n_wall_cells,
        "max_contact_length": max_len, "r_max": r_max, "r_mean": r_mean,
        "glyph_bounds": list(gb),
        "expected_glyph_bounds": expected,
        "normal_force_range": list(fr) if fr else None,
        "force_legend": legend, "colour_bar": bar.Title,
    }
    print(f"pv_render: wrote {out} (snapshot {k}, t = {t:.6g}, {n_particles} grains, {n_shown} contacts)")
    if args.json:
        print("PV_RENDER " + json.dumps(report))


if __name__ == "__main__":
    main(sys.argv[1:])
