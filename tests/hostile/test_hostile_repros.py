"""Issue 12's silent-wrong repros, end to end through the command line.

Before this issue each of these printed a biased number with exit 0. Now `estimate`
either gives the right number (checked against `exact`) or refuses with one line and a
non-zero exit; `--allow-support-violations` prints the biased number with its note.
"""

from __future__ import annotations

import json

import pytest

from isreplay import api
from isreplay.cli import main
from isreplay.policies import TabularPolicy
from isreplay.store import Store

LR = "isreplay/LeftRight-v0"
BEHAVIOUR = TabularPolicy([[1.0, 0.0], [0.5, 0.5]])  # never "right" after observation 0
BOLTZMANN = {"class": "boltzmann", "weights": [0.1, 0.2, 0.3, 0.4], "features": "onehot:2:2"}
UNIFORM = {"class": "tabular", "probs": [[0.5, 0.5], [0.5, 0.5]]}


def run(capsys, *args):
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("repro") / "store"
    api.simulate_to_store(LR, BEHAVIOUR, 200, path, seed=0)
    return path


@pytest.mark.parametrize("spec, exact", [(BOLTZMANN, 28.096), (UNIFORM, 39.0)], ids=["boltzmann", "tabular"])
def test_a_support_violation_is_refused_not_printed(capsys, store, tmp_path, spec, exact):
    """Item 1 (a Boltzmann target was never checked: 2.0 ± 0, ESS 200, exit 0; exact 28.10)."""
    target = tmp_path / "t.json"
    target.write_text(json.dumps(spec))
    assert api.exact_for_env(LR, target)["sources"]["reward"]["value"] == pytest.approx(exact, abs=1e-3)

    code, out, err = run(capsys, "estimate", store, "--target", target)
    assert code == 1 and out == ""
    last = err.strip().splitlines()[-1]
    assert last.startswith("isreplay: error: support violation") and "observation 0, action 1" in last
    assert "Traceback" not in err

    code, out, err = run(capsys, "estimate", store, "--target", target, "--json")
    d = json.loads(out)
    assert code == 1 and d["support_violations"] == ["observation 0, action 1"]
    assert any("estimate is biased" in n for n in d["notes"])

    code, out, err = run(capsys, "estimate", store, "--target", target, "--allow-support-violations")
    assert code == 0 and "reward: 2 ± 0" in out and "support violation" in err


def test_an_orphan_policy_row_hides_no_violation(capsys, store, tmp_path):
    """Item 2: a policy row with no trials (a writer died before its first trial file)
    used to count as a behaviour policy that covers everything: 2.0, exit 0 (exact 39.0)."""
    import shutil

    s = tmp_path / "store"
    shutil.copytree(store, s)
    Store.open(s).add_policy(TabularPolicy.uniform(2, 2))
    target = tmp_path / "t.json"
    target.write_text(json.dumps(UNIFORM))
    code, _, err = run(capsys, "estimate", s, "--target", target)
    assert code == 1 and "support violation" in err.strip().splitlines()[-1]
