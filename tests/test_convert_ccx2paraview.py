"""Series converter on files in ccx2paraview's layout (undeformed points + `U`, stress tensor `S`
with named components, `.pvd` with solver times): displacement detection, frame-time checks,
resampling, tensor components and von Mises."""

from __future__ import annotations

import numpy as np
import pytest

from data_tools.convert.__main__ import main
from data_tools.convert.series import FieldMap, convert_series
from maven_jax import data, meshgen

VTK_TETRA = 10


def _ascii(a) -> str:
    return " ".join(repr(float(x)) if isinstance(x, float) else str(x)
                    for x in np.asarray(a).ravel().tolist())


def write_vtu(path, points, tets, fields):
    """An ASCII VTU as VTK's XML writer lays it out; `fields`: name -> (array, component names)."""
    arrays = []
    for name, (a, comps) in fields.items():
        a = np.asarray(a, np.float64).reshape(len(points), -1)
        names = "".join(f' ComponentName{i}="{c}"' for i, c in enumerate(comps or ()))
        arrays.append(f'<DataArray type="Float64" Name="{name}" NumberOfComponents='
                      f'"{a.shape[1]}"{names} format="ascii">{_ascii(a)}</DataArray>')
    offsets = 4 * np.arange(1, len(tets) + 1)
    text = (
        '<?xml version="1.0"?>\n<VTKFile type="UnstructuredGrid" version="0.1" '
        'byte_order="LittleEndian">\n<UnstructuredGrid>\n'
        f'<Piece NumberOfPoints="{len(points)}" NumberOfCells="{len(tets)}">\n'
        f'<PointData>{"".join(arrays)}</PointData>\n'
        '<Points><DataArray type="Float64" NumberOfComponents="3" format="ascii">'
        f'{_ascii(np.asarray(points, np.float64))}</DataArray></Points>\n'
        '<Cells><DataArray type="Int64" Name="connectivity" format="ascii">'
        f'{_ascii(tets)}</DataArray><DataArray type="Int64" Name="offsets" format="ascii">'
        f'{_ascii(offsets)}</DataArray><DataArray type="UInt8" Name="types" format="ascii">'
        f'{_ascii(np.full(len(tets), VTK_TETRA))}</DataArray></Cells>\n'
        '</Piece>\n</UnstructuredGrid>\n</VTKFile>\n')
    path.write_text(text)


def write_pvd(path, times, names):
    """A `.pvd` as ccx2paraview's `write_pvd` writes it: file names relative to the .pvd."""
    rows = "".join(f'\t\t<DataSet file="{n}" timestep="{t}"/>\n' for t, n in zip(times, names))
    path.write_text('<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1" '
                    f'byte_order="LittleEndian">\n\t<Collection>\n{rows}\t</Collection>\n'
                    '</VTKFile>')


def mises_of_principal(p):
    """von Mises stress from sorted principal stresses [..., 3] (an independent formula)."""
    p1, p2, p3 = np.moveaxis(p, -1, 0)
    return np.sqrt(((p1 - p2) ** 2 + (p2 - p3) ** 2 + (p3 - p1) ** 2) / 2)


def f32(a):
    return np.asarray(a, np.float32).astype(np.float64)


def ccx_run(folder, times, legacy_mises=False, seed=0):
    """A CalculiX run converted by ccx2paraview: points never move; U = t * velocity (so linear
    interpolation in time is exact); S with components XX YY ZZ XY YZ ZX (+ Mises in the
    legacy layout), S_Principal Min/Mid/Max. Returns (pvd, points, tets, U, S)."""
    rng = np.random.default_rng(seed)
    points, tets = meshgen.tet_box((2, 1, 1), size=(2.0, 1.0, 1.0))
    velocity = f32(rng.normal(0, 0.05, points.shape))
    folder.mkdir(parents=True, exist_ok=True)
    names, us, ss = [], [], []
    for k, t in enumerate(times):
        u = f32(t * velocity)
        s = f32(rng.normal(0, 100, (len(points), 6)))
        tensor = s[:, [0, 3, 5, 3, 1, 4, 5, 4, 2]].reshape(-1, 3, 3)
        principal = np.sort(np.linalg.eigvalsh(tensor), axis=1)
        comps = ["XX", "YY", "ZZ", "XY", "YZ", "ZX"]
        stress = s
        if legacy_mises:
            mises = mises_of_principal(principal)[:, None]
            stress, comps = np.concatenate([s, mises], axis=1), [*comps, "Mises"]
        name = f"job.{k + 1:02d}.vtu"
        write_vtu(folder / name, points, tets, {"U": (u, ["D1", "D2", "D3"]),
                                                "S": (stress, comps),
                                                "S_Principal": (principal, ["Min", "Mid", "Max"])})
        names.append(name)
        us.append(u)
        ss.append(s)
    write_pvd(folder / "job.pvd", times, names)
    return folder / "job.pvd", points, tets, np.stack(us), np.stack(ss)


def _refused(tmp_path, src, **kw):
    with pytest.raises(data.DatasetError) as err:
        convert_series([src], tmp_path / "bad", **kw)
    msg = str(err.value)
    assert "\n" not in msg and "np." not in msg and "Error" not in msg
    assert not (tmp_path / "bad" / data.META_NAME).exists()
    return msg


def test_displacement_series_is_applied_or_refused(tmp_path):
    times = [0.25, 0.5, 0.75, 1.0]
    pvd, points, _, u, _ = ccx_run(tmp_path / "run", times)
    msg = _refused(tmp_path, pvd)
    assert f"{pvd}: positions: the frames' points never move but point field U" in msg
    assert "pass --displacement U" in msg
    ds = convert_series([pvd], tmp_path / "ds", fields=FieldMap(displacement="U"))
    traj = ds.split("train")[0]
    np.testing.assert_array_equal(traj["mesh_pos"], points.astype(np.float32))
    np.testing.assert_array_equal(traj["world_pos"], (points + u).astype(np.float32))
    assert ds.dt == pytest.approx(0.25)
    moved = np.abs(traj["world_pos"][-1] - traj["mesh_pos"]).max()
    assert moved == pytest.approx(np.abs(u[-1]).max(), rel=1e-6) and moved > 0.01
    kept = convert_series([pvd], tmp_path / "kept", fields=FieldMap(keep_points=True))
    np.testing.assert_array_equal(kept.split("train")[0]["world_pos"][-1], traj["mesh_pos"])


def test_stress_tensor_components_and_von_mises(tmp_path):
    pvd, _, _, _, s = ccx_run(tmp_path / "run", [1.0, 2.0, 3.0])
    tensor = s[..., [0, 3, 5, 3, 1, 4, 5, 4, 2]].reshape(*s.shape[:2], 3, 3)
    principal = np.sort(np.linalg.eigvalsh(tensor), axis=-1)
    mises = mises_of_principal(principal)
    disp = FieldMap(displacement="U", stress="S")
    got = convert_series([pvd], tmp_path / "vm", fields=disp).split("train")[0]["stress"][..., 0]
    np.testing.assert_allclose(got, mises, rtol=1e-5)
    ds = convert_series([pvd], tmp_path / "max",
                        fields=FieldMap(displacement="U", stress="S_Principal:Max"))
    np.testing.assert_allclose(ds.split("train")[0]["stress"][..., 0], principal[..., 2],
                               rtol=1e-5)
    msg = _refused(tmp_path, pvd, fields=FieldMap(displacement="U", stress="S_Principal"))
    assert "job.01.vtu: field S_Principal: 3 components per vertex (components: Min, Mid, Max)" \
        in msg and "S_Principal:COMPONENT" in msg
    msg = _refused(tmp_path, pvd, fields=FieldMap(displacement="U", stress="S:Mises"))
    assert "field S: no component 'Mises' (components: XX, YY, ZZ, XY, YZ, ZX)" in msg

    legacy, *_ = ccx_run(tmp_path / "legacy", [1.0, 2.0, 3.0], legacy_mises=True)
    ds = convert_series([legacy], tmp_path / "legacy_ds",
                        fields=FieldMap(displacement="U", stress="S:Mises"))
    np.testing.assert_allclose(ds.split("train")[0]["stress"][..., 0], mises, rtol=1e-5)


def test_non_uniform_times_are_refused_or_resampled(tmp_path):
    times = [0.0, 0.01, 0.02, 0.04, 0.06, 0.08]
    pvd, points, _, u, _ = ccx_run(tmp_path / "run", times)
    disp = FieldMap(displacement="U")
    msg = _refused(tmp_path, pvd, fields=disp)
    assert f"{pvd}: frame times: not uniform: step 3 (0.02 -> 0.04)" in msg
    assert "--dt" in msg and "--resample" in msg
    ds = convert_series([pvd], tmp_path / "dt", fields=disp, dt=0.5)
    assert ds.dt == 0.5 and ds.split("train")[0]["world_pos"].shape[0] == len(times)
    ds = convert_series([pvd], tmp_path / "rs", fields=disp, resample_dt=0.01)
    traj = ds.split("train")[0]
    assert ds.dt == pytest.approx(0.01) and traj["world_pos"].shape[0] == 9
    velocity = u[-1] / times[-1]
    want = points + np.arange(9)[:, None, None] * 0.01 * velocity
    np.testing.assert_allclose(traj["world_pos"], want, atol=1e-6)

    modes, *_ = ccx_run(tmp_path / "modes", [117.5, 310.2, 305.0])  # frequencies, not times
    msg = _refused(tmp_path, modes, fields=disp)
    assert "frame times: step 2 goes from 310.2 to 305, not increasing" in msg


def test_folder_and_pvd_give_the_same_dt(tmp_path):
    pvd, *_ = ccx_run(tmp_path / "run", [0.1, 0.2, 0.3])
    disp = FieldMap(displacement="U")
    thirds, *_ = ccx_run(tmp_path / "thirds", [0.33333, 0.66667, 1.0])  # .frd: 5 digits
    assert convert_series([thirds], tmp_path / "t", fields=disp).dt == pytest.approx(1 / 3,
                                                                                     rel=1e-5)
    a = convert_series([pvd], tmp_path / "a", fields=disp)
    b = convert_series([tmp_path / "run" / "job.*.vtu"], tmp_path / "b", fields=disp)
    c = convert_series([tmp_path / "run"], tmp_path / "c", fields=disp)
    assert a.dt == b.dt == c.dt == pytest.approx(0.1)
    np.testing.assert_array_equal(a.split("train")[0]["world_pos"],
                                  b.split("train")[0]["world_pos"])
    (tmp_path / "run" / "job.pvd").unlink()
    msg = _refused(tmp_path, tmp_path / "run", fields=disp)
    assert "run: frame times: none given" in msg and "pass --dt" in msg
    first, *_ = ccx_run(tmp_path / "first", [0.1, 0.2, 0.3])
    other, *_ = ccx_run(tmp_path / "other", [0.0, 0.2, 0.4])
    with pytest.raises(data.DatasetError, match=r"other/job.pvd: frame times: step 0.2 differs "
                                                r"from .*first/job.pvd's 0.1; pass --dt"):
        convert_series([first, other], tmp_path / "two", fields=disp)


def test_cli_flags_for_ccx_series(tmp_path, capsys):
    pvd, points, _, u, _ = ccx_run(tmp_path / "run", [0.0, 0.01, 0.03, 0.04])
    out = str(tmp_path / "ds")
    assert main(["series", str(pvd), "--out", out, "--displacement", "U"]) == 1
    err = [e for e in capsys.readouterr().err.splitlines() if e.startswith("error:")]
    assert len(err) == 1 and "step 2 (0.01 -> 0.03)" in err[0]
    assert main(["series", str(pvd), "--out", out, "--displacement", "U", "--resample", "0.01",
                 "--stress", "S_Principal:Min"]) == 0
    ds = data.Dataset(out)
    assert ds.dt == pytest.approx(0.01) and ds.split("train")[0]["world_pos"].shape[0] == 5
    assert main(["series", str(pvd), "--out", str(tmp_path / "k"), "--keep-points",
                 "--dt", "0.5"]) == 0
    np.testing.assert_array_equal(data.Dataset(tmp_path / "k").split("train")[0]["world_pos"][3],
                                  points.astype(np.float32))
