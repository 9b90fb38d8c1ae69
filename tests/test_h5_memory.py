"""The HDF5 memory measurement writes what it says: meshio's layout in the two formats."""

import h5py

from experiments.research import h5_memory


def test_each_format_writes_meshio_s_layout_in_its_own_superblock(tmp_path):
    """One dataset per frame and field (`data0`, `data1`, ...), VERTICES x 3 each; the default
    format's superblock is version 0, the 1.8 format's version 2 (HDF5 file format
    specification, byte 8); the curve has a point at the start and every EVERY frames."""
    for name, version in (("default", 0), ("1.8", 2)):
        path = tmp_path / f"{name}.h5"
        curve = h5_memory.write(str(path), h5_memory.FORMATS[name], frames=6, vertices=5,
                                every=3)
        assert [k for k, _ in curve] == [0, 3, 6]
        assert all(mib > 0 for _, mib in curve)
        assert path.read_bytes()[8] == version
        with h5py.File(path, "r") as f:
            count = 6 * h5_memory.DATASETS_PER_FRAME
            assert sorted(f) == sorted(f"data{k}" for k in range(count))
            assert f[f"data{count - 1}"].shape == (5, 3)
