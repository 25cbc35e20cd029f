"""Scenes: example files parse, round trip through the H5MD file, bad input."""

import glob
import os

import pytest

from warpfoam.h5md import H5MDWriter, read_parameters
from warpfoam.scene import Scene, SceneError, load_scene, scene_from_dict, scene_from_toml

HERE = os.path.dirname(__file__)
EXAMPLES = sorted(glob.glob(os.path.join(HERE, "..", "scenes", "*.toml")))


def test_there_are_examples_for_each_protocol():
    names = {os.path.basename(p) for p in EXAMPLES}
    assert {"equilibrate.toml", "startup.toml", "steady.toml", "preshear.toml", "flow_curve.toml",
            "quickstart.toml"} <= names
    kinds = {tuple(s.kind for s in load_scene(p).protocol) for p in EXAMPLES}
    assert ("equilibrate",) in kinds
    assert ("equilibrate", "shear", "equilibrate", "shear") in kinds
    assert any("flow_curve" in k for k in kinds)


@pytest.mark.parametrize("path", EXAMPLES, ids=os.path.basename)
def test_example_parses_and_round_trips_through_the_file(path, tmp_path):
    scene = load_scene(path)
    assert isinstance(scene, Scene)
    # scene -> TOML text -> scene
    assert scene_from_toml(scene.to_toml()) == scene
    # scene -> file parameters/ -> scene
    h5 = tmp_path / "p.h5"
    H5MDWriter(str(h5), n_bubbles=4, radii=[1, 1, 1, 1], parameters=scene.to_dict(), scene_toml=scene.to_toml(),
               versions={"warpfoam": "test", "warp": "test"}, position_dtype="f4")
    back = scene_from_dict(read_parameters(str(h5)))
    assert back == scene
    assert back.to_dict() == scene.to_dict()


def test_defaults_are_explicit_after_resolution():
    scene = scene_from_toml('[[protocol]]\nkind = "shear"\nshear_rate = 0.5\n')
    d = scene.to_dict()
    assert d["system"]["n_bubbles"] == 256 and d["law"]["name"] == "approximate"
    assert d["protocol"][0] == {"kind": "shear", "shear_rate": 0.5, "strain": 1.0, "warmup_strain": 0.0}
    # the skin is the engine's choice unless a number is given, and survives the round trip either way
    assert d["dynamics"]["skin"] == "auto"
    for skin in ('"auto"', "0.2"):
        scene = scene_from_toml(f'[dynamics]\nskin = {skin}\n[[protocol]]\nkind = "shear"\nshear_rate = 0.5\n')
        assert scene.dynamics.skin == (0.2 if skin == "0.2" else "auto")
        assert scene_from_toml(scene.to_toml()) == scene


def test_custom_distribution_table_round_trips():
    text = ('[system]\ndistribution = {relative_width = 0.1, truncation = 2.0, minimum_radius = 0.2}\n'
            '[[protocol]]\nkind = "equilibrate"\n')
    scene = scene_from_toml(text)
    assert scene.system.distribution.relative_width == 0.1
    assert scene_from_toml(scene.to_toml()) == scene


BAD = [
    ('[system]\nn_bubble = 256\n[[protocol]]\nkind = "equilibrate"\n', "system.n_bubble", "unknown key; allowed keys"),
    ('[system]\nn_bubbles = "many"\n[[protocol]]\nkind = "equilibrate"\n', "system.n_bubbles", "must be an integer"),
    ('[system]\nn_bubbles = 200\n[[protocol]]\nkind = "equilibrate"\n', "system.n_bubbles", "4k³"),
    ('[system]\ngas_fraction = 0.0\n[[protocol]]\nkind = "equilibrate"\n', "system.gas_fraction", "(0.0, 2.0]"),
    ('[system]\ndistribution = "bimodal"\n[[protocol]]\nkind = "equilibrate"\n', "system.distribution", "'wide'"),
    ('[law]\nname = "hertz"\n[[protocol]]\nkind = "equilibrate"\n', "law.name", "'approximate', 'rigorous', 'harmonic'"),
    ('[law]\nn_max = 40\n[[protocol]]\nkind = "equilibrate"\n', "law.n_max", "[1, 26]"),
    ('[law]\nconstants = "lacasse"\n[[protocol]]\nkind = "equilibrate"\n', "law.constants", "'fit', 'table'"),
    ('[law]\nname = "harmonic"\nconstants = "table"\n[[protocol]]\nkind = "equilibrate"\n', "law.constants",
     "'harmonic' has none"),
    ('[dynamics]\ndt = -0.1\n[[protocol]]\nkind = "equilibrate"\n', "dynamics.dt", "(0.0, 10.0]"),
    ('[dynamics]\nintegrator = "rk4"\n[[protocol]]\nkind = "equilibrate"\n', "dynamics.integrator", "'heun'"),
    ('[dynamics]\nskin = "wide"\n[[protocol]]\nkind = "equilibrate"\n', "dynamics.skin", "'auto' or a number"),
    ('[dynamics]\nskin = 6.0\n[[protocol]]\nkind = "equilibrate"\n', "dynamics.skin", "[0.0, 5.0]"),
    ('[record]\nobservables = ["stress", "vorticity"]\n[[protocol]]\nkind = "equilibrate"\n', "record.observables",
     "allowed: stress"),
    ('[record]\nevery = 0\n[[protocol]]\nkind = "equilibrate"\n', "record.every", "[1, ∞)"),
    ('[run]\ndevice = "tpu"\n[[protocol]]\nkind = "equilibrate"\n', "run.device", "'auto', 'cpu'"),
    ('[run]\nprecision = "half"\n[[protocol]]\nkind = "equilibrate"\n', "run.precision", "'float32', 'float64'"),
    ('[system]\nn_bubbles = 256\n', "protocol", "missing"),
    ('[[protocol]]\nkind = "spin"\n', "protocol[0].kind", "'equilibrate', 'shear', 'flow_curve'"),
    ('[[protocol]]\nkind = "shear"\nshear_rate = 0\n', "protocol[0].shear_rate", "non-zero"),
    ('[[protocol]]\nkind = "flow_curve"\nshear_rates = []\n', "protocol[0].shear_rates", "non-empty list"),
    ('[[protocol]]\nkind = "shear"\nrate = 0.1\n', "protocol[0].rate", "unknown key"),
    ('[physics]\nx = 1\n[[protocol]]\nkind = "shear"\n', "physics", "unknown section"),
]


@pytest.mark.parametrize("text,key,allowed", BAD, ids=[b[1] + ":" + b[2][:12] for b in BAD])
def test_bad_scene_names_file_key_and_allowed(tmp_path, text, key, allowed):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(SceneError) as info:
        load_scene(path)
    message = str(info.value)
    assert message.startswith(f"{path}: {key}: ")
    assert allowed in message
    assert "\n" not in message


@pytest.mark.parametrize("name,law", [("approximate", "ApproximateLaw"), ("rigorous", "RigorousLaw"),
                                      ("harmonic", "HarmonicLaw")])
def test_the_scene_s_law_is_the_engine_s(name, law):
    from warpfoam.scene import engine_config

    scene = scene_from_toml(f'[law]\nname = "{name}"\nn_min = 3\nn_max = 18\n[[protocol]]\nkind = "equilibrate"\n')
    config = engine_config(scene, device="cpu")
    assert type(config.law).__name__ == law
    if name != "harmonic":  # the clamp of n reaches the law
        assert (config.law.n_min, config.law.n_max) == (3, 18)
        assert config.law.constants == "fit"
        table = scene_from_toml(f'[law]\nname = "{name}"\nconstants = "table"\n[[protocol]]\nkind = "equilibrate"\n')
        assert engine_config(table, device="cpu").law.constants == "table"
        # the constants are part of what a run computes (at their default, the key is left out of the hash:
        # scenes written before it hash as they did)
        from warpfoam.scene import results_hash

        assert results_hash(table) != results_hash(scene_from_toml(
            f'[law]\nname = "{name}"\n[[protocol]]\nkind = "equilibrate"\n'))


def test_a_scene_s_hash_is_what_it_was():
    # the hash names a run's results (a study's done runs, a file's scene): keys added since keep it, at their
    # defaults (pinned: this scene hashed so before law.constants and run.accuracy existed)
    from warpfoam.scene import results_hash

    scene = scene_from_toml('[system]\nn_bubbles = 108\ngas_fraction = 0.85\n[law]\nname = "rigorous"\n'
                            '[[protocol]]\nkind = "equilibrate"\n[[protocol]]\nkind = "shear"\nshear_rate = 0.1\n'
                            'strain = 1.0\n')
    assert results_hash(scene) == "9a462608b001920500f94ff49578b913b924862ceba8ecb3a614c59f24af6f32"


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(SceneError, match="no such file"):
        load_scene(tmp_path / "nope.toml")
    (tmp_path / "broken.toml").write_text("[system\n")
    with pytest.raises(SceneError, match="not valid TOML"):
        load_scene(tmp_path / "broken.toml")
