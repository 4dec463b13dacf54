"""A dataset remembers the system it was made with: OCP settings, planning model, compiled MJCF.
Loading or resuming it with another one is one line naming what changed, exit 2."""

import json
import os
import textwrap

import pytest

from optimal_control.dataset import DatasetError, load_dataset

PLUGIN = textwrap.dedent("""
    import dataclasses
    from optimal_control.systems import pendulum

    def make_system():
        s = pendulum.make_system()
        s = dataclasses.replace(s.variant(mass_scale={mass}), name="pend2")
        nominal = s.dynamics_function()
        return dataclasses.replace(s, dynamics=lambda x, u: nominal(x, {gain} * u), _cache={{}})
""")


def _write(path, mass=1.0, gain=1.0):
    path.write_text(PLUGIN.format(mass=mass, gain=gain))
    os.utime(path, ns=(os.stat(path).st_atime_ns, os.stat(path).st_mtime_ns + 10**9))


def _generate(cli, plugin, out):
    return cli("generate", plugin, "--split", "validation", "--n", 3, "--out", out,
               "--no-codegen", "--quiet", "--max-sweeps", 0)


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    from tests.conftest import run_cli

    d = tmp_path_factory.mktemp("integrity")
    plugin = d / "pend2.py"
    _write(plugin)
    res = _generate(run_cli, plugin, d / "ds")
    assert res.returncode == 0, res.stderr
    return d, plugin


@pytest.mark.parametrize("change, what", [({"gain": 1.001}, "planning model"),
                                          ({"mass": 1.001}, "MJCF model")])
def test_load_and_resume_name_what_changed(made, change, what, cli):
    d, plugin = made
    manifest = json.loads((d / "ds" / "manifest.json").read_text())
    assert set(manifest["settings_parts"]) == {"ocp", "dynamics", "mjcf"}
    # an unfinished run of the same request (its run.json is the manifest's request)
    work = d / f"unfinished-{what[:4]}" / ".work"
    work.mkdir(parents=True)
    (work / "run.json").write_text(json.dumps(manifest))
    _write(plugin, **change)
    try:
        with pytest.raises(DatasetError, match=rf"\({what} changed\); regenerate it"):
            load_dataset(d / "ds")
        for out, whose in ((d / "ds", "dataset"), (work.parent, "the unfinished run in")):
            res = _generate(cli, plugin, out)
            lines = res.stderr.strip().splitlines()
            assert res.returncode == 2 and len(lines) == 1, res.stderr
            assert (f"{whose} '{out}' was generated with other dynamics of system 'pend2' "
                    f"({what} changed); regenerate it or use --out elsewhere") in lines[0]
        res = cli("dataset", "info", d / "ds")
        assert res.returncode == 2 and f"({what} changed)" in res.stderr, res.stderr
    finally:
        _write(plugin)
    assert len(load_dataset(d / "ds")) == 3  # the original system loads it again


def test_datasets_without_recorded_parts_still_load(made, tmp_path):
    """Manifests written before the parts were stored hold the OCP settings hash only."""
    import shutil

    d, _ = made
    old = tmp_path / "old"
    shutil.copytree(d / "ds", old)
    m = json.loads((old / "manifest.json").read_text())
    system = load_dataset(d / "ds").system
    m["settings_hash"] = system.settings_parts()["ocp"]
    del m["settings_parts"]
    (old / "manifest.json").write_text(json.dumps(m))
    assert len(load_dataset(old)) == 3
    m["settings_hash"] = "0" * 16
    (old / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match=r"other settings .*\(OCP settings changed\)"):
        load_dataset(old)
