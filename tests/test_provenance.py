"""twin.provenance: what every result file records, checked on a scratch git repository."""

import subprocess

from twin.provenance import git_state, provenance, relative_path
from conftest import ROOT


def _git(root, *args):
    subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=root, check=True,
                   capture_output=True)


def test_a_tree_is_clean_unless_code_changed_and_result_files_do_not_count(tmp_path):
    (tmp_path / "experiments" / "results").mkdir(parents=True)
    (tmp_path / "code.py").write_text("a = 1\n")
    (tmp_path / "experiments" / "results" / "bench.json").write_text("{}\n")
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "add", ".")
    _git(tmp_path, "commit", "-q", "-m", "x")
    state = git_state(tmp_path)
    assert state["git_clean"] is True and len(state["git_revision"]) == 40
    (tmp_path / "experiments" / "results" / "bench.json").write_text('{"new": 1}\n')  # a result re-made
    assert git_state(tmp_path)["git_clean"] is True
    (tmp_path / "code.py").write_text("a = 2\n")  # the code that makes results changed
    assert git_state(tmp_path)["git_clean"] is False
    assert git_state(tmp_path / "experiments")["git_revision"] == state["git_revision"]


def test_no_absolute_path_of_this_machine_in_a_provenance():
    assert relative_path(ROOT / "scenes" / "regular.toml") == "scenes/regular.toml"
    assert relative_path("/somewhere/else/x.toml") == "x.toml"
    prov = provenance(["/abs/bin/twin", "bench", "sim", "--out", str(ROOT / "experiments" / "results" / "b.json")])
    assert prov["command"] == "twin bench sim --out experiments/results/b.json"
    assert {"git_revision", "git_clean", "packages", "machine", "command"} <= set(prov)
    assert all(isinstance(v, (str, type(None))) for v in prov["packages"].values())
