"""A results page is the run's report: `trajmoe publish` copies it with its figures and data,
and refuses a directory that holds no report saying what made it."""

import json

from eval import provenance


def _run_dir(tmp_path, record=True):
    run = tmp_path / "runs" / "demo"
    run.mkdir(parents=True)
    (run / "success.png").write_bytes(b"\x89PNG fake")
    (run / "table1.md").write_text("# Demo\n\n| a |\n|---|\n\n## Figures\n\n"
                                   "![success](success.png)\n")
    (run / "table1.json").write_text("[]\n")
    body = {"wall_s": 3.0, "stages": []}
    if record:
        body["run"] = {**provenance.run_record(started=provenance.utc_now(), wall_s=3.0),
                       "report": "table1.md"}
    (run / "stages.json").write_text(json.dumps(body))
    return run


def test_publish_copies_the_report_and_its_figures_with_links_that_resolve(tmp_path, cli):
    run = _run_dir(tmp_path)
    to = tmp_path / "docs" / "results"
    (to / "demo").mkdir(parents=True)
    (to / "demo" / "stale.png").write_bytes(b"old")  # a figure the new report no longer has
    done = cli("publish", run, "--to", to)
    assert done.returncode == 0, done.stderr
    page = (to / "demo.md").read_text()
    assert "![success](demo/success.png)" in page
    assert (to / "demo" / "success.png").read_bytes() == b"\x89PNG fake"
    assert (to / "demo" / "table1.json").is_file() and (to / "demo" / "stages.json").is_file()
    assert not (to / "demo" / "stale.png").exists()
    # a hand-written analysis below the marker survives a second publication
    from eval.publish import ANALYSIS_MARKER

    (to / "demo.md").write_text(page + f"\n{ANALYSIS_MARKER}\n\nWhy row a is low.\n")
    assert cli("publish", run, "--to", to).returncode == 0
    again = (to / "demo.md").read_text()
    assert again.startswith(page.rstrip("\n"))
    assert again.endswith(f"{ANALYSIS_MARKER}\n\nWhy row a is low.\n")


def test_publish_refuses_what_is_no_report_in_one_line(tmp_path, cli):
    to = tmp_path / "out"
    for run in (tmp_path / "missing", _run_dir(tmp_path, record=False)):
        done = cli("publish", run, "--to", to)
        assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert not to.exists()  # nothing written


def test_the_header_names_date_commit_command_machine_and_reuse():
    record = provenance.run_record(started="2026-01-02 03:04 UTC", wall_s=3725.0,
                                   command="trajmoe reproduce demo", reused=["training set"])
    assert record["machine"].split(", ")[1].endswith("CPUs")
    assert record["commit"]  # a commit here (a git checkout), the version elsewhere
    row = provenance.header_lines(record)[2]
    assert row.startswith("| 2026-01-02 03:04 UTC |")
    assert "`trajmoe reproduce demo`" in row
    assert "1 h 2 min 5 s (reused from an earlier run: training set)" in row
