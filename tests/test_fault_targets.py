"""The symmetric fault grammar (docs/faults.md, "Targets"): every link fault kind takes one link,
a list, ``all``, the leader links (``leader-i``, ``leader``) and lists mixing them; ``ticks = 0``
and ``p = 0`` change nothing; the leader link can be cut, lost, burst and delayed, the same bits
in both engines (the distributed run's equality is in tests/test_faults.py)."""

from __future__ import annotations

import numpy as np
import pytest

from formation.contract.errors import ScenarioError
from formation.contract.scenario import load_scenario
from formation.simulation.batch import run_batch
from formation.simulation.reference import run_reference
from tests.helpers import assert_same_trajectory

SCENARIO = "paper-example-2"  # follower 1 hears the leader; edges 1-2 1-3 2-3 2-4 3-5 4-5


def faults_of(*specs: str) -> tuple:
    return load_scenario(SCENARIO, ["run.T=1"], list(specs)).faults


@pytest.mark.fast
@pytest.mark.parametrize(
    "kind", ["cut", "loss p=0.1", "burst p_good_to_bad=0.1 p_bad_to_good=0.5", "delay ticks=2"]
)
def test_every_link_kind_takes_every_target_form(kind: str) -> None:
    name, _, rest = kind.partition(" ")
    forms = {
        "1-2": (((1, 2),), ()),
        "1-2,2-3": (((1, 2), (2, 3)), ()),
        "all": (None, ()),
        "leader-1": ((), (1,)),
        "leader": ((), (1,)),
        "all,leader": (None, (1,)),
        "3-5,leader-1": (((3, 5),), (1,)),
    }
    for form, (links, leader) in forms.items():
        (f,) = faults_of(f"{name} link={form} {rest}".strip())
        assert (f.links, f.leader) == (links, leader), form


@pytest.mark.fast
def test_leader_cut_takes_lists_and_all() -> None:
    (f,) = faults_of("leader_cut follower=all t0=0.2")
    assert f.followers == (1,)
    sc = load_scenario(
        SCENARIO, ["run.T=1", "topology.leader_links=[1, 4]"], ["leader_cut follower=1,4"]
    )
    assert sc.faults[0].followers == (1, 4)


@pytest.mark.fast
@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("delay link=leader-2 ticks=1", "link: follower 2 has no leader link"),
        ("delay link=all ticks=-1", "ticks: expected a whole number of ticks >= 0, got -1"),
        ("cut link=nowhere", 'link: expected a link [i, j], "all", "leader", "leader-i"'),
        ("partition link=all", "link: unknown key for a partition fault"),
        ("loss link=all p=1.5", "p: must be in [0.0, 1.0], got 1.5"),
    ],
)
def test_a_form_not_allowed_is_one_line_naming_the_key(spec: str, message: str) -> None:
    with pytest.raises(ScenarioError) as err:
        faults_of(spec)
    text = str(err.value)
    assert "\n" not in text and message in text, text


@pytest.mark.fast
@pytest.mark.parametrize(
    "identity", ["delay link=all,leader ticks=0", "loss link=all,leader p=0", "cut link=all t0=5"]
)
def test_zero_faults_are_the_identity(identity: str) -> None:
    clean = run_reference(load_scenario(SCENARIO, ["run.T=1"])).trajectory
    same = run_reference(load_scenario(SCENARIO, ["run.T=1"], [identity])).trajectory
    assert_same_trajectory(same, clean)


NEW_FORMS = [
    "delay link=all,leader ticks=2 t0=0.3 t1=1.2",
    "loss link=leader,1-2 p=0.3",
    "cut link=all t0=1.3 t1=1.4",
    "burst link=leader-1 p_good_to_bad=0.2 p_bad_to_good=0.3 t0=1.4",
]


@pytest.mark.fast
def test_new_forms_same_bits_in_both_engines_and_they_act() -> None:
    sc = load_scenario(SCENARIO, ["run.T=1.8"], NEW_FORMS)
    boxes: dict[int, list] = {}
    ref = run_reference(sc, on_inboxes=lambda k, b: boxes.__setitem__(k, list(b))).trajectory
    assert_same_trajectory(run_batch(sc).trajectory, ref)
    dt = sc.run.dt
    assert not ref.leader_up[: round(1.4 / dt), 0].all()  # the leader link's loss
    assert (ref.link_state[round(1.3 / dt) : round(1.4 / dt)] != 0).all()  # cut link=all
    # the delayed leader link carries the leader's state of tick k - 2 (or nothing)
    for k in range(round(0.3 / dt), round(1.2 / dt)):
        row = boxes[k][0].leader
        if row is not None:
            assert row == np.concatenate([ref.p0[k - 2], ref.v0[k - 2]]).tolist(), k
            assert ref.leader_up[k, 0] and ref.leader_up[k - 2, 0]
