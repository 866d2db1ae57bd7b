"""Manifests record the git commit of the code that ran and whether its tree was dirty, when they can."""
import shutil
import subprocess

import pytest

from wadc.io.output import git_source, manifest


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_commit_and_dirty_flag_of_a_checkout(tmp_path):
    def git(*args):
        return subprocess.run(["git", "-C", str(tmp_path), *args], capture_output=True, text=True,
                              check=True).stdout.strip()
    git("init", "-q")
    (tmp_path / "a.py").write_text("x = 1\n")
    git("add", "a.py")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "a")
    assert git_source(tmp_path) == {"commit": git("rev-parse", "HEAD"), "dirty": False}
    (tmp_path / "a.py").write_text("x = 2\n")
    assert git_source(tmp_path) == {"commit": git("rev-parse", "HEAD"), "dirty": True}


def test_no_checkout_or_no_git_gives_none_not_an_error(tmp_path, monkeypatch):
    assert git_source(tmp_path) is None                       # a folder outside any repository
    monkeypatch.setenv("PATH", str(tmp_path))                 # git not found
    assert git_source() is None
    assert manifest("x", {}, None)["source"] is None
