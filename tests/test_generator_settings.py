"""GeneratorSettings: one object for the generator's search settings, checked in one place and
built alike by the Python API, ``trajmoe generate``'s flags and an experiment's ``[data]``."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from eval.config import ExperimentConfig, parse
from optimal_control.errors import TrajmoeError
from optimal_control.generate import GeneratorSettings, generate
from optimal_control.registry import get_system

MODELS = '[[models]]\nid = "snn"\nmodel = "snn"\n'


def _config(data: str, source: str = "x.toml"):
    return parse(tomllib.loads(f'system = "pendulum"\n[data]\n{data}\n{MODELS}'), source)


@pytest.mark.parametrize("kw, needle", [
    ({"neighbours": -1}, "neighbours (--neighbours) must be an integer >= 0, got -1"),
    ({"max_sweeps": 1.5}, "max_sweeps (--max-sweeps) must be an integer >= 0, got 1.5"),
    ({"fill_neighbours": 0}, "fill_neighbours (--fill-neighbours) must be an integer >= 1"),
    ({"per_class": True}, "per_class (--per-class) must be an integer >= 0, got True"),
    ({"shard_size": 0}, "shard_size must be an integer >= 1, got 0"),
    ({"cold_fraction": 0.0}, "cold_fraction (--cold-fraction) must be in (0, 1], got 0.0"),
    ({"cold_fraction": 1.5}, "cold_fraction (--cold-fraction) must be in (0, 1]"),
    ({"fill": "rings"}, "fill (--fill) must be one of nearest, waves, got 'rings'"),
    ({"recheck": (1, -2)}, "recheck (--recheck) must be expert classes (integers >= 0)"),
    ({"smooth": "1,2"}, "smooth (--smooth) must be expert classes"),
    ({"recheck": (1, 2), "smooth": (2,)}, "share classes [2]: a class is rugged or smooth"),
    ({"jit": 1}, "jit must be true or false"),
])
def test_settings_are_checked_when_made(kw, needle):
    with pytest.raises(TrajmoeError) as exc:
        GeneratorSettings(**kw)
    assert needle in str(exc.value)


def test_classes_are_normalised_and_defaults_resolved_by_the_system():
    s = GeneratorSettings(recheck=[2, 1, 2], smooth=())
    assert s.recheck == (1, 2) and s.smooth == () and hash(s) == hash(
        GeneratorSettings(recheck=(1, 2), smooth=()))
    pendulum = get_system("pendulum")
    sampling = pendulum.sampling
    small = GeneratorSettings().resolved(pendulum, 100)
    assert (small.cold_fraction, small.per_class, small.max_sweeps, small.fill) == (
        1.0, 0, sampling.max_sweeps, sampling.fill)
    assert small.shard_size is None  # depends on the worker count: generate's choice
    big = GeneratorSettings(max_sweeps=2).resolved(pendulum, 4 * sampling.cold_samples)
    assert big.cold_fraction == 0.25 and big.per_class == 2 and big.max_sweeps == 2
    with pytest.raises(TrajmoeError, match=r"recheck \(--recheck\): 'pendulum' has expert "
                                           r"classes 0..2, got 3"):
        GeneratorSettings(recheck=(3,)).resolved(pendulum, 10)


def test_generate_takes_the_settings_or_their_fields_not_both(tmp_path):
    with pytest.raises(TypeError, match="not both"):
        generate("pendulum", tmp_path / "x", settings=GeneratorSettings(), per_class=1)
    with pytest.raises(TypeError, match=r"unexpected keyword arguments \['per_klass'\]"):
        generate("pendulum", tmp_path / "x", per_klass=1)
    with pytest.raises(TrajmoeError, match="per_class"):  # checked before anything is written
        generate("pendulum", tmp_path / "x", per_class=-1)
    assert not (tmp_path / "x").exists()


def test_the_cli_flags_build_the_settings():
    from eval.cli import build_parser
    from eval.cmd_data import generator_settings

    args = build_parser().parse_args([
        "generate", "pendulum", "--out", "d", "--neighbours", "4", "--max-sweeps", "2",
        "--cold-fraction", "0.5", "--fill-neighbours", "3", "--per-class", "1",
        "--fill", "waves", "--recheck", "2,1", "--smooth", "none", "--no-codegen"])
    assert generator_settings(args) == GeneratorSettings(
        neighbours=4, max_sweeps=2, cold_fraction=0.5, fill_neighbours=3, per_class=1,
        fill="waves", recheck=(1, 2), smooth=(), jit=False)
    plain = build_parser().parse_args(["generate", "pendulum", "--out", "d"])
    assert generator_settings(plain) == GeneratorSettings()


def test_data_table_describes_both_datasets():
    cfg = _config("validation_n = 40\ntrain_cold_fraction = 0.5\n"
                  "validation_cold_fraction = 0.25\nneighbours = 6\nmax_sweeps = 3\n"
                  "fill_neighbours = 4\nper_class = 1\nfill = \"waves\"\nrecheck = [2]\n"
                  "smooth = [0]")
    shared = dict(neighbours=6, max_sweeps=3, fill_neighbours=4, per_class=1, fill="waves",
                  recheck=(2,), smooth=(0,))
    assert cfg.data.generator("train") == GeneratorSettings(cold_fraction=0.5, **shared)
    assert cfg.data.generator("validation") == GeneratorSettings(cold_fraction=0.25, **shared)
    assert cfg.data.recheck == (2,) and hash(cfg.data)  # TOML arrays kept as tuples


@pytest.mark.parametrize("data, needle", [
    ("per_class = -1", "x.toml: [data] per_class (--per-class) must be an integer >= 0"),
    ("validation_cold_fraction = 1.5", "x.toml: [data] validation_cold_fraction: cold_fraction"),
    ("train_cold_fraction = 0", "x.toml: [data] train_cold_fraction: cold_fraction"),
    ("recheck = [1]\nsmooth = [1]", "x.toml: [data] recheck and smooth"),
    ("neighbors = 4", "unknown key 'neighbors' in [data]; did you mean 'neighbours'?"),
])
def test_bad_data_keys_are_one_line_naming_the_file(data, needle):
    with pytest.raises(TrajmoeError) as exc:
        _config(data)
    assert needle in str(exc.value) and "\n" not in str(exc.value)


def test_shipped_configs_ask_the_generator_for_what_they_asked_before():
    """The datasets the shipped configs make are unchanged: the generator settings are those
    the experiment passed before the settings object (the vehicle's validation cold fraction,
    defaults otherwise)."""
    configs = Path(__file__).resolve().parent.parent / "eval" / "configs"
    for name in ("pendulum", "vehicle", "quadrotor"):
        assert (configs / f"{name}.toml").is_file()
        cfg = ExperimentConfig.load(name)
        assert cfg.data.generator("train") == GeneratorSettings()
        cold = 0.2 if name == "vehicle" else None
        assert cfg.data.generator("validation") == GeneratorSettings(cold_fraction=cold)


def test_the_experiment_hands_its_data_settings_to_the_generator(tmp_path, monkeypatch):
    import optimal_control.generate as gen_mod
    from eval.experiment import run_experiment

    calls = []

    class Stop(Exception):
        pass

    def fake(spec, out, **kw):
        calls.append(kw)
        if len(calls) == 2:
            raise Stop
        return type("Made", (), {"manifest": {}})()

    monkeypatch.setattr(gen_mod, "generate", fake)
    cfg = _config("train_n = 30\nvalidation_n = 10\nvalidation_cold_fraction = 0.5\n"
                  "per_class = 1\nmax_sweeps = 2")
    with pytest.raises(Stop):
        run_experiment(cfg, tmp_path / "run", quiet=True)
    assert [(c["split"], c["n"], c["settings"]) for c in calls] == [
        ("train", 30, GeneratorSettings(per_class=1, max_sweeps=2)),
        ("validation", 10, GeneratorSettings(cold_fraction=0.5, per_class=1, max_sweeps=2))]
