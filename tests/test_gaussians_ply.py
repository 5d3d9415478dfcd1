from pathlib import Path

import numpy as np
import pytest

from langsurf.errors import LangsurfError
from langsurf.formats import gaussians as ply_format
from tests.helpers import gaussian_data, graphdeco_ply


@pytest.mark.parametrize("degree,features", [(3, ()), (0, ()), (1, ("lang", "ins"))])
def test_round_trip(tmp_path: Path, degree: int, features: tuple[str, ...]) -> None:
    data = gaussian_data(degree=degree, features=features)
    ply_format.write(tmp_path / "g.ply", data)
    back = ply_format.read(tmp_path / "g.ply")
    assert back.sh_degree == degree
    for name in ("means", "sh_dc", "sh_rest", "opacity_logits", "log_scales", "quats"):
        np.testing.assert_array_equal(getattr(back, name), getattr(data, name))
    assert set(back.features) == set(features)
    for name in features:
        np.testing.assert_array_equal(back.features[name], data.features[name])
    assert back.provenance == {"stage": 1}


@pytest.mark.parametrize("dtype", ["<f4", ">f4", "<f8"])
def test_reads_graphdeco_layout(tmp_path: Path, dtype: str) -> None:
    data = gaussian_data(degree=3)
    graphdeco_ply(tmp_path / "point_cloud.ply", data, dtype, extra=["filter_3D"])
    back = ply_format.read(tmp_path / "point_cloud.ply")
    np.testing.assert_allclose(back.sh_rest, data.sh_rest, rtol=1e-6)  # same channel-major regrouping
    np.testing.assert_allclose(back.quats, data.quats, rtol=1e-6)
    assert back.features == {} and back.provenance == {}


def test_written_layout_is_graphdeco_order(tmp_path: Path) -> None:
    data = gaussian_data(n=3, degree=1)
    ply_format.write(tmp_path / "g.ply", data)
    raw = (tmp_path / "g.ply").read_bytes()
    header, body = raw.split(b"end_header\n")
    props = [line.split()[-1].decode() for line in header.splitlines() if line.startswith(b"property")]
    assert props[:9] == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    assert props[9:18] == [f"f_rest_{i}" for i in range(9)]
    assert props[18:] == ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    table = np.frombuffer(body, dtype="<f4").reshape(3, len(props))
    np.testing.assert_array_equal(table[:, 9:12], data.sh_rest[:, :, 0])  # f_rest_0..2: red channel
    np.testing.assert_array_equal(table[:, 22:26], data.quats)


def test_other_tools_open_it(tmp_path: Path) -> None:
    import trimesh

    data = gaussian_data(n=11)
    ply_format.write(tmp_path / "g.ply", data)
    cloud = trimesh.load(tmp_path / "g.ply")
    np.testing.assert_allclose(np.asarray(cloud.vertices), data.means, rtol=1e-6)


def test_missing_properties_are_named(tmp_path: Path) -> None:
    path = tmp_path / "bad.ply"
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n" + b"\0" * 12)
    with pytest.raises(LangsurfError, match=r"missing properties f_dc_0, .*opacity, scale_0.*rot_3"):
        ply_format.read(path)


def test_truncated_and_not_ply(tmp_path: Path) -> None:
    data = gaussian_data()
    ply_format.write(tmp_path / "g.ply", data)
    raw = (tmp_path / "g.ply").read_bytes()
    (tmp_path / "t.ply").write_bytes(raw[:-10])
    with pytest.raises(LangsurfError, match="truncated"):
        ply_format.read(tmp_path / "t.ply")
    (tmp_path / "x.ply").write_text("hello")
    with pytest.raises(LangsurfError, match="not a PLY"):
        ply_format.read(tmp_path / "x.ply")
