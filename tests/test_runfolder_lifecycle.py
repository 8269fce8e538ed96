"""The one life of a run folder (rigsim.outputs.runfolder.lifecycle): committed whole, kept when a partial
result is marked, discarded on any other error or Ctrl-C, never half-written under its name."""

import pytest

from rigsim.outputs import runfolder


def _leftovers(tmp_path):
    return sorted(p.name for p in tmp_path.iterdir() if p.name != "out")


def test_a_finished_body_commits_the_folder(tmp_path):
    out = tmp_path / "out"
    with runfolder.lifecycle(out, force=False) as folder:
        (folder.path / "metrics.json").write_text("{}")
        assert not out.exists()  # written under a temporary name until it is whole
    assert (out / "metrics.json").exists() and (out / runfolder.MARKER).exists()
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("error", [RuntimeError("a failure"), KeyboardInterrupt()])
def test_an_error_discards_the_folder_and_goes_on(tmp_path, error):
    out = tmp_path / "out"
    closed = []
    with pytest.raises(type(error)):
        with runfolder.lifecycle(out, force=False, on_error=lambda: closed.append(True)) as folder:
            (folder.path / "signals.npz").write_text("half")
            raise error
    assert not out.exists() and _leftovers(tmp_path) == [] and closed == [True]


def test_a_kept_partial_result_is_committed_and_the_error_goes_on(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(RuntimeError, match="diverged"):
        with runfolder.lifecycle(out, force=False) as folder:
            (folder.path / "metrics.json").write_text('{"status": "diverged"}')
            folder.keep()
            raise RuntimeError("diverged")
    assert (out / "metrics.json").read_text() == '{"status": "diverged"}'


def test_force_replaces_only_a_rigsim_folder_and_a_refusal_leaves_it_as_it_is(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "thesis.tex").write_text("mine")
    with pytest.raises(runfolder.ScenarioError, match="rigsim did not make"):
        with runfolder.lifecycle(out, force=True):
            pass
    assert (out / "thesis.tex").read_text() == "mine"
    assert _leftovers(tmp_path) == []
