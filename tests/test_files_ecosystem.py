"""Files the ecosystem opens: MDAnalysis reads the H5MD output as written
(the sheared box, positions and, through the GSD export as topology, the
radii), and the GSD export carries the tilt, the diameters and the contact
numbers frame by frame."""

import numpy as np
import pytest

h5py = pytest.importorskip("h5py")
pytest.importorskip("tomli_w")
gsd_hoomd = pytest.importorskip("gsd.hoomd")

# MDAnalysis guessing atom types and masses for bubbles that have none
pytestmark = pytest.mark.filterwarnings("ignore:there is no reference attributes")

from test_files_robust import write_scene  # noqa: E402

from warpfoam.cli import main as cli_main  # noqa: E402
from warpfoam.plot import contact_numbers_of  # noqa: E402


@pytest.fixture(scope="module")
def run_files(tmp_path_factory):
    """A real ``warpfoam run`` (float64, frames during the relaxation and the
    shear) and its ``warpfoam export --gsd``."""
    folder = tmp_path_factory.mktemp("eco")
    scene = write_scene(folder, trajectory_every=25, relax_steps=200, strain=0.6)  # frames between records too
    assert cli_main(["run", str(scene), "--out", str(folder / "out"), "--quiet"]) == 0
    h5 = folder / "out" / "s.h5md"
    gsd_path = folder / "out" / "s.gsd"
    assert cli_main(["export", str(h5), "--gsd"]) == 0
    return h5, gsd_path


def h5_frames(path):
    with h5py.File(path, "r") as f:
        bubbles = f["particles/bubbles"]
        return {
            "step": bubbles["position/step"][()], "time": bubbles["position/time"][()],
            "position": bubbles["position/value"][()], "edges": bubbles["box/edges/value"][()],
            "offset": bubbles["box/lees_edwards_offset/value"][()], "radius": bubbles["radius"][()],
            "contact_number": bubbles["contact_number/value"][()],
        }


def test_units_are_reduced_and_say_so(run_files):
    h5, _ = run_files
    with h5py.File(h5, "r") as f:
        physical = []
        f.visititems(lambda name, obj: physical.append(name) if "unit" in obj.attrs else None)
        assert physical == []  # no H5MD unit: these are not physical units
        assert f["particles/bubbles/position/value"].attrs["reduced_unit"] == "<R>"
        assert f["particles/bubbles/position/time"].attrs["reduced_unit"] == "tau_d"
        assert f["observables/stress/value"].attrs["reduced_unit"] == "sigma/<R>"
        assert "mean bubble radius" in f["parameters/units"].attrs["length"]


def test_mdanalysis_reads_box_positions_and_radii_frame_by_frame(run_files):
    mda = pytest.importorskip("MDAnalysis")
    from MDAnalysis.coordinates.H5MD import H5MDReader
    from MDAnalysis.lib.mdamath import triclinic_vectors

    h5, gsd_path = run_files
    want = h5_frames(h5)
    n = len(want["radius"])
    assert want["offset"].max() > 0.1  # sheared frames, where the box is triclinic
    # reduced units carry no H5MD unit, so MDAnalysis converts nothing (convert_units=False);
    # the topology with the radii is the GSD export, the trajectory the H5MD file as written
    universes = [mda.Universe(str(gsd_path), str(h5), convert_units=False),
                 mda.Universe(str(h5), n_atoms=n, convert_units=False)]
    for u in universes:
        assert isinstance(u.trajectory, H5MDReader)
        assert u.atoms.n_atoms == n and len(u.trajectory) == len(want["step"])
        for t, ts in enumerate(u.trajectory):
            assert ts.data["step"] == want["step"][t] and ts.time == pytest.approx(want["time"][t])
            # a = (L, 0, 0), b = (offset, L, 0), c = (0, 0, L), as MDAnalysis rebuilds them from its dimensions
            np.testing.assert_allclose(triclinic_vectors(ts.dimensions), want["edges"][t], rtol=0, atol=2e-5)
            np.testing.assert_allclose(ts.dimensions[:3], np.linalg.norm(want["edges"][t], axis=1), rtol=1e-6)
            np.testing.assert_allclose(ts.positions, want["position"][t], rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(universes[0].atoms.radii, want["radius"], rtol=1e-6)


def test_gsd_export_tilt_radii_and_contact_numbers_frame_by_frame(run_files):
    h5, gsd_path = run_files
    want = h5_frames(h5)
    with gsd_hoomd.open(str(gsd_path), "r") as traj:
        assert len(traj) == len(want["step"])
        for t, frame in enumerate(traj):
            L = want["edges"][t][0, 0]
            lx, ly, lz, xy, xz, yz = frame.configuration.box
            assert frame.configuration.step == want["step"][t]
            assert (lx, ly, lz) == pytest.approx((L, L, L)) and (xz, yz) == (0, 0)
            assert xy == pytest.approx(want["offset"][t] / L, rel=1e-6, abs=1e-7)
            np.testing.assert_allclose(frame.particles.diameter, 2 * want["radius"], rtol=1e-6)
            recomputed = contact_numbers_of(want["position"][t], want["radius"], L, want["offset"][t])
            np.testing.assert_array_equal(frame.particles.charge.astype(int), want["contact_number"][t])
            np.testing.assert_array_equal(recomputed, want["contact_number"][t])
            # and the contacts counted from the GSD's own positions, in its tilted box
            p = frame.particles.position.astype(np.float64) + 0.5 * L
            from_gsd = contact_numbers_of(np.mod(p, L), want["radius"], L, want["offset"][t])
            assert np.mean(from_gsd == want["contact_number"][t]) > 0.99  # float32 positions
