"""Hostile probes of the store on the file system (issue 12, items 3, 8, 9 and 15).

* 3: the denominators cache is keyed on content (an edit that keeps a file's size and
  modification time is seen), and a corrupt cache is discarded with a note;
* 8: concurrent writers creating a new store all keep their trials;
* 9: file modes follow the umask;
* 15: symbolic links in a store are refused, by ``validate`` and by the reader, naming the link.
"""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from isreplay import api
from isreplay.cli import main
from isreplay.data import Trial
from isreplay.estimators import MixtureEstimator
from isreplay.policies import TabularPolicy, policy_from_spec
from isreplay.store import Store

from helpers import discrete_info, tree_digest

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "data" / "leftright-store"
TARGET = ROOT / "data" / "target.json"
LR = "isreplay/LeftRight-v0"
UNIFORM = {"class": "tabular", "probs": [[0.5, 0.5], [0.5, 0.5]]}
#: the example store's estimate of data/target.json, and the estimate after the spec edit below
EXAMPLE_ESTIMATE, EDITED_ESTIMATE = 62.5312, 53.1591


def run(capsys, *args):
    """Run the CLI in-process; returns (exit code, stdout, stderr)."""
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


def fresh_value(store: Path, target) -> float:
    """The estimate with the denominators computed from the trials (no cache)."""
    data = Store.open(store).load()
    data._log_density = None
    return MixtureEstimator().estimate(target, data).value()


def edit_in_place(path: Path, old: bytes, new: bytes) -> None:
    """Overwrite bytes of a file in place, keeping its size and its modification time."""
    assert len(old) == len(new)
    st = path.stat()
    raw = path.read_bytes()
    assert raw.count(old) >= 1
    with open(path, "r+b") as f:
        f.write(raw.replace(old, new))
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert path.stat().st_size == st.st_size and path.stat().st_mtime_ns == st.st_mtime_ns


# --------------------------------------------------------------------------- item 3: the cache
def test_cache_sees_a_same_size_edit_of_a_policy_spec(tmp_path, capsys):
    """Issue 12 item 3: editing a behaviour spec in place (size and mtime kept) must not
    reuse the old denominators. Before the fix the second estimate stayed at 62.5312
    (the cache key was file names and sizes); a cache-free run gives 53.1591."""
    store = tmp_path / "store"
    shutil.copytree(EXAMPLE, store, ignore=shutil.ignore_patterns(".cache"))
    code, out, _ = run(capsys, "estimate", store, "--target", TARGET, "--json")
    assert code == 0 and json.loads(out)["sources"]["reward"]["value"] == pytest.approx(EXAMPLE_ESTIMATE, abs=1e-4)
    assert (store / ".cache" / "log_density.npz").is_file()
    edit_in_place(store / "policies" / "p-1986efe7236d4484.parquet", b"[[0.3,0.7],[0.8,0.2]]", b"[[0.7,0.3],[0.8,0.2]]")

    nocache = tmp_path / "nocache"
    shutil.copytree(store, nocache, ignore=shutil.ignore_patterns(".cache"))
    with_cache = run(capsys, "estimate", store, "--target", TARGET, "--json")
    without = run(capsys, "estimate", nocache, "--target", TARGET, "--json")
    assert with_cache == without  # the cache changes nothing: a number, or the same refusal
    if with_cache[0] == 0:
        assert json.loads(with_cache[1])["sources"]["reward"]["value"] == pytest.approx(EDITED_ESTIMATE, abs=1e-4)
    assert f"{EXAMPLE_ESTIMATE}" not in with_cache[1]


def test_cache_sees_a_same_size_edit_of_a_trial_file(tmp_path):
    """Flip one logged action in a trial file (plain encoding: the size is unchanged, the
    mtime is restored): the estimate must equal the cache-free one (before the fix: the
    stale denominators were used)."""
    store = Store.create(tmp_path / "s", discrete_info())
    rng = np.random.default_rng(3)
    trials = [Trial(rng.integers(0, 2, 8), rng.integers(0, 2, 8), rng.integers(0, 2, (8, 1)).astype(float)) for _ in range(40)]
    store.append(trials, TabularPolicy([[0.5, 0.5], [0.5, 0.5]]))
    store.append(trials[:20], TabularPolicy([[0.9, 0.1], [0.2, 0.8]]))
    (path,) = [p for p in store.trial_files() if pq.read_metadata(p).num_rows == 40]
    table = pq.read_table(path)
    plain = dict(compression="none", use_dictionary=False, write_statistics=False)
    pq.write_table(table, path, **plain)

    target = TabularPolicy([[0.2, 0.8], [0.7, 0.3]])
    before = api.estimate_from_store(store.path, target).value()
    assert before == pytest.approx(fresh_value(store.path, target), abs=1e-12)
    assert (store.cache_dir / "log_density.npz").is_file()

    acts = table.column("actions").to_pylist()
    acts[0][0] = 1 - acts[0][0]
    field = table.schema.field("actions")
    edited = table.set_column(table.column_names.index("actions"), field, pa.array(acts, field.type))
    st = path.stat()
    pq.write_table(edited, path, **plain)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert path.stat().st_size == st.st_size  # the edit keeps the size

    after = api.estimate_from_store(store.path, target).value()
    assert after == pytest.approx(fresh_value(store.path, target), abs=1e-12)
    assert after != pytest.approx(before, abs=1e-9)


def _valid_cache(tmp_path: Path) -> tuple[Path, dict]:
    store = tmp_path / "store"
    shutil.copytree(EXAMPLE, store, ignore=shutil.ignore_patterns(".cache"))
    api.estimate_from_store(store, TARGET)
    with np.load(store / ".cache" / "log_density.npz") as z:
        return store, {k: z[k] for k in z.files}


def _savez(path: Path, **arrays) -> None:
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def _corrupt(kind: str, path: Path, good: dict) -> None:
    fp, ld = good["fingerprint"], good["log_density"]
    if kind == "garbage":
        path.write_bytes(b"not a cache at all")
    elif kind == "truncated zip":
        path.write_bytes(path.read_bytes()[:100])
    elif kind in ("nan", "+inf", "-inf"):
        bad = ld.copy()
        bad[3] = {"nan": np.nan, "+inf": np.inf, "-inf": -np.inf}[kind]
        _savez(path, fingerprint=fp, log_density=bad)
    elif kind == "float32":
        _savez(path, fingerprint=fp, log_density=ld.astype(np.float32))
    elif kind == "2-d":
        _savez(path, fingerprint=fp, log_density=ld.reshape(-1, 1))
    elif kind == "too short":
        _savez(path, fingerprint=fp, log_density=ld[:-1])
    elif kind == "too long":
        _savez(path, fingerprint=fp, log_density=np.concatenate([ld, ld]))
    elif kind == "no fingerprint":
        _savez(path, log_density=ld)
    elif kind == "object array":
        with open(path, "wb") as f:
            np.savez(f, fingerprint=fp, log_density=np.array([{"a": 1}] * len(ld), dtype=object))
    elif kind == "a directory":
        path.unlink()
        path.mkdir()
    else:
        raise AssertionError(kind)


CORRUPTIONS = ["garbage", "truncated zip", "nan", "+inf", "-inf", "float32", "2-d", "too short", "too long",
               "no fingerprint", "object array", "a directory"]


@pytest.mark.parametrize("kind", CORRUPTIONS)
def test_a_corrupt_cache_is_discarded_with_a_note_and_rebuilt(tmp_path, capsys, kind):
    """Issue 12 item 3: a cache that cannot be read, has the wrong shape or dtype, or holds
    a non-finite denominator is never used and never a traceback; the store says so in
    ``Store.cache_notes``, and the estimate is the cache-free one. Before the fix: NaN gave
    'nan ± nan' with exit 0, a truncated zip a BadZipFile traceback, a 2-d array a TypeError."""
    store, good = _valid_cache(tmp_path)
    path = store / ".cache" / "log_density.npz"
    _corrupt(kind, path, good)

    s = Store.open(store)
    data = s.load()
    assert data._log_density is None  # not used
    assert len(s.cache_notes) == 1 and str(path) in s.cache_notes[0] and "corrupt" in s.cache_notes[0]
    assert data.log_density == pytest.approx(good["log_density"], abs=1e-12)

    code, out, err = run(capsys, "estimate", store, "--target", TARGET, "--json")
    assert code == 0 and "Traceback" not in err
    assert json.loads(out)["sources"]["reward"]["value"] == pytest.approx(EXAMPLE_ESTIMATE, abs=1e-4)
    if kind != "a directory":  # rebuilt: the next reader uses it, with no note
        s2 = Store.open(store)
        assert s2.load()._log_density is not None and s2.cache_notes == []


def test_a_stale_cache_is_ignored_without_a_note(tmp_path):
    """A cache from before an append is stale, not corrupt: no note, recomputed, rewritten."""
    store, _ = _valid_cache(tmp_path)
    s = Store.open(store)
    rng = np.random.default_rng(0)
    s.append([Trial(rng.integers(0, 2, 5), rng.integers(0, 2, 5), np.zeros((5, 1)))], policy_from_spec(UNIFORM))
    s2 = Store.open(store)
    assert s2.load()._log_density is None and s2.cache_notes == []


# --------------------------------------------------------------------------- item 8: concurrent creation
WRITER = r"""
import os, sys, time
from isreplay.cli import main
ready, go = sys.argv[1], sys.argv[2]
open(ready, "w").close()
while not os.path.exists(go):
    time.sleep(0.0005)
main(sys.argv[3:])
"""


def _race(tmp_path: Path, store: Path, n_writers: int, policy: Path, tag: str) -> list[subprocess.CompletedProcess]:
    go = tmp_path / f"go-{tag}"
    procs, ready = [], []
    for w in range(n_writers):
        r = tmp_path / f"ready-{tag}-{w}"
        ready.append(r)
        args = ["simulate", LR, "--policy", str(policy), "--trials", "1", "--seed", str(w), "--store", str(store)]
        procs.append(subprocess.Popen([sys.executable, "-c", WRITER, str(r), str(go), *args],
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path))
    deadline = time.monotonic() + 120
    while not all(r.exists() for r in ready):
        assert time.monotonic() < deadline, "writers did not start"
        assert all(p.poll() is None for p in procs), [p.communicate() for p in procs if p.poll() is not None]
        time.sleep(0.01)
    go.touch()  # every writer has imported isreplay: release them together
    return [subprocess.CompletedProcess(p.args, p.wait(), *p.communicate()) for p in procs]


@pytest.mark.parametrize("existing", ["missing", "empty dir"])
def test_concurrent_writers_creating_a_new_store_all_keep_their_trials(tmp_path, existing):
    """Issue 12 item 8: writers started together (released by a barrier after their imports)
    into a store that does not exist yet all succeed. Before the fix, 9 rounds in 10 lost
    one or two writers' trials to 'directory is not empty and holds no store.json'."""
    policy = tmp_path / "uniform.json"
    policy.write_text(json.dumps(UNIFORM))
    n_writers = 4
    for rnd in range(3):
        store = tmp_path / f"store{rnd}"
        if existing == "empty dir":
            store.mkdir()
        results = _race(tmp_path, store, n_writers, policy, f"{existing}-{rnd}")
        errors = [r.stderr.strip() for r in results if r.returncode != 0]
        assert errors == [], f"round {rnd}: {errors}"
        s = Store.open(store)
        assert s.load().n_trials == n_writers
        assert s.validate() == []
        assert sorted(p.name for p in store.iterdir()) == ["policies", "store.json", "trials"]
    leftovers = [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]
    assert leftovers == []  # the losers' temporary directories are gone


def test_create_refuses_a_foreign_directory_and_leaves_it_unchanged(tmp_path):
    from isreplay.errors import StoreError

    d = tmp_path / "mine"
    d.mkdir()
    (d / "notes.txt").write_text("hello")
    before = tree_digest(d)
    with pytest.raises(StoreError, match="directory is not empty and holds no store.json"):
        Store.create(d, discrete_info())
    assert tree_digest(d) == before and sorted(p.name for p in tmp_path.iterdir()) == ["mine"]


# --------------------------------------------------------------------------- item 9: modes
def _mode(p: Path) -> int:
    return stat.S_IMODE(p.lstat().st_mode)


def _write_everything(root: Path) -> Path:
    store = Store.create(root, discrete_info())
    rng = np.random.default_rng(0)
    store.append([Trial(rng.integers(0, 2, 6), rng.integers(0, 2, 6), np.ones((6, 1))) for _ in range(5)],
                 policy_from_spec(UNIFORM))
    api.estimate_from_store(root, TabularPolicy([[0.3, 0.7], [0.6, 0.4]]))  # writes .cache
    return root


@pytest.mark.parametrize("umask, file_mode, dir_mode", [(0o022, 0o644, 0o755), (0o002, 0o664, 0o775), (0o077, 0o600, 0o700)])
def test_file_modes_follow_the_umask(tmp_path, umask, file_mode, dir_mode):
    """Issue 12 item 9: before the fix every file was 0600 (mkstemp), whatever the umask."""
    old = os.umask(umask)
    try:
        root = _write_everything(tmp_path / "s")
    finally:
        os.umask(old)
    files = [root / "store.json", *root.glob("policies/*.parquet"), *root.glob("trials/*.parquet"), root / ".cache" / "log_density.npz"]
    assert len(files) == 4 and all(p.is_file() for p in files)
    assert {str(p.relative_to(root)): oct(_mode(p)) for p in files} == {str(p.relative_to(root)): oct(file_mode) for p in files}
    dirs = [root, root / "policies", root / "trials", root / ".cache"]
    assert {p.name: oct(_mode(p)) for p in dirs} == {p.name: oct(dir_mode) for p in dirs}


def test_cli_simulate_under_umask_027_writes_group_readable_files(tmp_path):
    """The real CLI in a process whose umask is 027: files 0640, directories 0750."""
    policy = tmp_path / "uniform.json"
    policy.write_text(json.dumps(UNIFORM))
    store = tmp_path / "s"
    cmd = [sys.executable, "-c", "import os, sys; os.umask(0o027); from isreplay.cli import main; main(sys.argv[1:])",
           "simulate", LR, "--policy", str(policy), "--trials", "3", "--store", str(store)]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    modes = {str(p.relative_to(store)): oct(_mode(p)) for p in [store, *store.rglob("*")]}
    assert modes.pop(".") == oct(0o750)
    assert modes and all(m == (oct(0o750) if (store / k).is_dir() else oct(0o640)) for k, m in modes.items()), modes


# --------------------------------------------------------------------------- item 15: symbolic links
def _example(tmp_path: Path) -> Path:
    store = tmp_path / "store"
    shutil.copytree(EXAMPLE, store, ignore=shutil.ignore_patterns(".cache"))
    return store


def _link_file_outside(store: Path, rel: str, outside: Path) -> Path:
    """Move ``store/rel`` outside the store and leave a symbolic link to it in its place."""
    link = store / rel
    outside.mkdir(exist_ok=True)
    target = outside / link.name
    shutil.move(link, target)
    link.symlink_to(target)
    return link


def _link_dir_outside(store: Path, rel: str, outside: Path) -> Path:
    link = store / rel
    target = outside / rel
    shutil.move(link, target)
    link.symlink_to(target, target_is_directory=True)
    return link


def _make_link(kind: str, store: Path, outside: Path) -> Path:
    if kind == "trial file":
        return _link_file_outside(store, f"trials/{sorted(os.listdir(store / 'trials'))[0]}", outside)
    if kind == "policy file":
        return _link_file_outside(store, f"policies/{sorted(os.listdir(store / 'policies'))[0]}", outside)
    if kind == "store.json":
        return _link_file_outside(store, "store.json", outside)
    if kind in ("trials dir", "policies dir"):
        outside.mkdir(exist_ok=True)
        return _link_dir_outside(store, kind.split()[0], outside)
    if kind == "trial file inside":  # a second name for a file of the same store
        first = sorted((store / "trials").iterdir())[0]
        link = store / "trials" / "20991231T000000000000Z-aaaaaaaaaaaa.parquet"
        link.symlink_to(first.name)
        return link
    raise AssertionError(kind)


LINKS = ["trial file", "policy file", "store.json", "trials dir", "policies dir", "trial file inside"]


@pytest.mark.parametrize("kind", LINKS)
def test_symbolic_links_in_a_store_are_refused_by_validate_and_the_reader(tmp_path, capsys, kind):
    """Issue 12 item 15: every symbolic link inside a store is refused, naming the link (and
    saying when it points outside the store). Before the fix each of these validated and
    was estimated, except the second name of a trial file, refused only as duplicate ids."""
    store = _example(tmp_path)
    link = _make_link(kind, store, tmp_path / "outside")
    before = tree_digest(tmp_path)

    code, out, err = run(capsys, "validate", store)
    assert code == 1 and str(link) in err and "symbolic link" in err and "Traceback" not in err
    for args in (["estimate", store, "--target", TARGET], ["info", store]):
        code, out, err = run(capsys, *args)
        assert code == 1 and out == ""
        assert err.startswith("isreplay: error: ") and err.count("\n") == 1
        assert str(link) in err and "symbolic link" in err
    assert tree_digest(tmp_path) == before  # nothing written, inside or outside
    if kind != "trial file inside":
        assert "outside the store" in err


def test_a_symlinked_cache_dir_is_neither_read_nor_written(tmp_path, capsys):
    """.cache pointing outside: estimate works without it (a note), writes nothing outside,
    and validate names the link."""
    store = _example(tmp_path)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (store / ".cache").symlink_to(outside, target_is_directory=True)
    s = Store.open(store)
    data = s.load()
    assert data._log_density is None and any("symbolic link" in n for n in s.cache_notes)
    code, out, err = run(capsys, "estimate", store, "--target", TARGET, "--json")
    assert code == 0 and json.loads(out)["sources"]["reward"]["value"] == pytest.approx(EXAMPLE_ESTIMATE, abs=1e-4)
    assert list(outside.iterdir()) == []
    code, _, err = run(capsys, "validate", store)
    assert code == 1 and str(store / ".cache") in err and "symbolic link" in err


def test_a_directory_named_like_a_trial_file_is_refused(tmp_path, capsys):
    """pyarrow would read a directory as a data set: a trial 'file' must be a regular file."""
    store = _example(tmp_path)
    d = store / "trials" / "20991231T000000000000Z-bbbbbbbbbbbb.parquet"
    d.mkdir()
    shutil.copy(sorted((store / "trials").glob("2026*.parquet"))[0], d / "part-0.parquet")
    code, _, err = run(capsys, "estimate", store, "--target", TARGET)
    assert code == 1 and str(d) in err and "not a regular file" in err
    code, _, err = run(capsys, "validate", store)
    assert code == 1 and str(d) in err


def test_the_store_path_itself_may_be_a_symbolic_link(tmp_path, capsys):
    """Documented: the store directory may be reached through a link; links inside it are refused."""
    store = _example(tmp_path)
    alias = tmp_path / "alias"
    alias.symlink_to(store, target_is_directory=True)
    code, out, _ = run(capsys, "estimate", alias, "--target", TARGET, "--json")
    assert code == 0 and json.loads(out)["sources"]["reward"]["value"] == pytest.approx(EXAMPLE_ESTIMATE, abs=1e-4)
    assert run(capsys, "validate", alias)[0] == 0
