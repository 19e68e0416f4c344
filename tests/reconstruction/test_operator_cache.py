"""Where the operator cache goes (--cache-dir, NLOSPIPE_CACHE, beside the input, the user cache) and
``nlospipe cache list|clean``."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest
from cli_runner import SMALL_RIG, invoke

from nlospipe.errors import NlosError
from nlospipe.reconstruction import operator_cache
from nlospipe.reconstruction.operator_cache import CACHE_ENV, resolve_cache_dir

RIG = SMALL_RIG


@pytest.fixture
def no_env(monkeypatch, tmp_path):
    monkeypatch.delenv(CACHE_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))


def test_the_cache_goes_beside_the_input_by_default(no_env, tmp_path):
    folder, note = resolve_cache_dir(tmp_path / "data" / "t.zarr")
    assert folder == (tmp_path / "data" / "operators").resolve() and note is None


def test_explicit_and_environment_folders_win_and_must_be_writable(no_env, monkeypatch, tmp_path):
    assert resolve_cache_dir(tmp_path / "t.zarr", tmp_path / "mine")[0] == tmp_path / "mine"
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "env"))
    assert resolve_cache_dir(tmp_path / "t.zarr")[0] == tmp_path / "env"
    assert resolve_cache_dir(tmp_path / "t.zarr", tmp_path / "mine")[0] == tmp_path / "mine"
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    with pytest.raises(NlosError, match=r"\(\$NLOSPIPE_CACHE\) cannot be written"):
        monkeypatch.setenv(CACHE_ENV, str(blocker / "sub"))
        resolve_cache_dir(tmp_path / "t.zarr")
    with pytest.raises(NlosError, match="--cache-dir"):
        resolve_cache_dir(tmp_path / "t.zarr", blocker / "sub")


def test_a_cache_folder_inside_a_store_is_refused(no_env, tmp_path):
    """Operators cached into a store (--cache-dir pointing at the input, or below it) would break
    its checksum: refused, and the store stays valid."""
    from nlospipe.stores.store import open_store

    store = tmp_path / "t.zarr"
    assert invoke("simulate", "correlation", "--rig", RIG, "-o", store).exit_code == 0
    for folder in (store, store / "sub"):
        with pytest.raises(NlosError, match="is inside the store"):
            resolve_cache_dir(tmp_path / "t.zarr", folder)
    assert open_store(store, verify=True).record["complete"]


def test_a_read_only_input_folder_falls_back_to_the_user_cache_with_a_note(no_env, monkeypatch, tmp_path):
    real = operator_cache.writable
    data = tmp_path / "dataset"
    monkeypatch.setattr(operator_cache, "writable", lambda f: not str(Path(f)).startswith(str(data)) and real(f))
    folder, note = resolve_cache_dir(data / "t.zarr")
    assert folder == tmp_path / "xdg" / "nlospipe" / "operators"
    assert "read-only" in note and str(folder) in note


def test_writable_is_tried_not_guessed(tmp_path):
    assert operator_cache.writable(tmp_path / "not" / "yet")
    (tmp_path / "f").write_text("")
    assert not operator_cache.writable(tmp_path / "f")
    assert not operator_cache.writable(Path("/proc/nlospipe-cache"))


def test_reconstruct_uses_cache_dir_and_cache_list_and_clean_see_it(no_env, tmp_path):
    capture, calibration = tmp_path / "c.zarr", tmp_path / "cal.zarr"
    assert invoke("simulate", "capture", "--rig", RIG, "--frames", "2", "-o", capture).exit_code == 0
    assert invoke("simulate", "correlation", "--rig", RIG, "-o", calibration).exit_code == 0
    cache = tmp_path / "cache"
    result = invoke("reconstruct", capture, "--calibration", calibration, "-o", tmp_path / "v.zarr",
                    "--cache-dir", cache, "--max-iter", "2", "--irl1-rounds", "1")
    assert result.exit_code == 0, result.output
    cached = sorted(cache.glob("P-*.zarr"))
    assert len(cached) == 1 and not (tmp_path / "operators").exists()
    # a temporary left by a killed write, old enough to be stale, and a young one (maybe still writing)
    stale, young = cache / "P-0123.zarr.tmp-aaaaaaaaaaaa", cache / "P-4567.zarr.tmp-bbbbbbbbbbbb"
    stale.mkdir()
    young.mkdir()
    hours_ago = time.time() - 2 * 3600
    os.utime(stale, (hours_ago, hours_ago))
    kinds = {e.path.name: (e.kind, e.detail) for e in operator_cache.list_entries([cache])}
    assert kinds[stale.name] == ("temporary", "left from an interrupted write")
    assert kinds[young.name] == ("temporary", "being written (young)") and kinds[cached[0].name][0] == "operator"
    result = invoke("cache", "list", cache)
    assert result.exit_code == 0 and "3 entries" in result.text
    result = invoke("cache", "clean", cache)
    assert result.exit_code == 0 and "removed 1 entries" in result.text
    assert not stale.exists() and young.exists() and cached[0].exists()
    result = invoke("cache", "clean", cache, "--older-than", "1")
    assert cached[0].exists()                                   # written just now
    result = invoke("cache", "clean", cache, "--all")
    assert result.exit_code == 0 and not cached[0].exists()
    assert invoke("cache", "list", tmp_path / "nowhere").exit_code == 1


def test_cache_list_looks_in_the_operators_folder_here(tmp_path, monkeypatch):
    """reconstruct caches P in operators/ beside its input; cache list, run where the input is,
    found nothing there (a walkthrough found it), and its message now names where it looked."""
    from nlospipe.reconstruction.operator_cache import default_dirs

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("NLOSPIPE_CACHE", raising=False)
    assert Path("operators") not in default_dirs()
    (tmp_path / "operators").mkdir()
    assert Path("operators") in default_dirs()
    result = invoke("cache", "list")
    assert result.exit_code == 0 and "./operators" in " ".join(result.output.split())


@pytest.mark.parametrize("days", [-1.0, float("nan")])
def test_clean_refuses_a_negative_age_before_removing_anything(tmp_path, days):
    """operator_cache.clean checks its age itself (the CLI's --older-than maps onto it)."""
    from nlospipe.errors import SettingsError

    stale = tmp_path / ".tmp-old"
    stale.mkdir()
    os.utime(stale, (0, 0))
    with pytest.raises(SettingsError, match=r"^older_than_days: must be >= 0 days"):
        operator_cache.clean([tmp_path], days)
    assert stale.exists()
    result = invoke("cache", "clean", tmp_path, "--older-than", "-1")
    assert result.exit_code == 1 and "--older-than: must be >= 0 days" in result.output and stale.exists()
