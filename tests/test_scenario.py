"""Scenario files (contract/scenario/): the shipped ones load, overrides work, and every bad
file is refused with a ScenarioError naming the source and the key; through the CLI a bad file is
exit code 2 and one line on stderr, never a traceback."""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formation.contract.errors import ScenarioError
from formation.contract.scenario import (
    SinusoidInput,
    load_scenario,
    scenario_from_dict,
    shipped_scenarios,
)


def refused(raw: dict[str, Any], match: str, overrides: tuple[str, ...] = ()) -> ScenarioError:
    """Assert the dict is refused with a message matching ``match`` (a regex); return the error."""
    with pytest.raises(ScenarioError, match=match) as info:
        scenario_from_dict(raw, source="bad.toml", overrides=overrides)
    err = info.value
    assert str(err).startswith("bad.toml: "), str(err)
    assert "\n" not in str(err)
    return err


# --------------------------------------------------------------------------------------------
# The shipped scenarios
# --------------------------------------------------------------------------------------------


@pytest.mark.fast
def test_shipped_scenarios_load() -> None:
    paper = {"paper-example-1", "paper-example-2", "cp-stress"}
    assert set(shipped_scenarios()) >= paper
    for name in shipped_scenarios():
        assert load_scenario(name).name == name
    for name in sorted(paper):
        sc = load_scenario(name)
        assert sc.run.ticks == 6000 and sc.n == 5
        assert sc.topology.edges == ((1, 2), (1, 3), (2, 3), (2, 4), (3, 5), (4, 5))
        assert sc.topology.leader_links == (1,)
        law = sc.law
        assert (law.k1, law.k2, law.r, law.r_out, law.r_bar) == (-1.0, -0.3, 1.0, 5.0, 6.0)
        assert (law.R_t, law.R_in, law.R_out, law.delta_ca, law.delta_conn) == (
            32.0,
            35.0,
            39.0,
            200.0,
            200.0,
        )


@pytest.mark.fast
def test_example1_as_in_the_paper() -> None:
    sc = load_scenario("paper-example-1")
    assert sc.dim == 2 and sc.law.k3 == 0.0 and sc.leader.input.kind == "zero"
    assert sc.leader.p == (2.0, -2.0) and sc.leader.v == (1.5, 1.5)
    s3, s2 = math.sqrt(3), math.sqrt(2)
    want = [(0, 0), (s3, 1), (1, s3), (s3 + s2, 1 + s2), (1 + s2, s3 + s2)]
    for f, w in zip(sc.followers, want, strict=True):
        np.testing.assert_allclose(f.tau.at(0.0)[0], -7.5 * np.array(w), rtol=1e-15, atol=0)
        assert f.tau.is_constant


@pytest.mark.fast
def test_example2_offsets_as_paper_notes_read_them() -> None:
    """tau_p2(t) = [0, 8 + 2 sin(0.5 t), -6]; tau_v = cos(0.5 t) [0, 1, 0] etc.;
    tau_p5 = [0,0,-12]."""
    sc = load_scenario("paper-example-2")
    assert sc.dim == 3 and sc.law.k3 == 5.0
    assert isinstance(sc.leader.input, SinusoidInput)
    s3 = math.sqrt(3)
    dirs = [(0, 0, 0), (0, 1, 0), (-s3 / 2, -0.5, 0), (s3 / 2, -0.5, 0), (0, 0, 0)]
    base = [(0, 0, 0), (0, 8, -6), (-4 * s3, -4, -6), (4 * s3, -4, -6), (0, 0, -12)]
    for t in (0.0, 1.3, 7.0, 42.0):
        for f, b, w in zip(sc.followers, base, dirs, strict=True):
            tau_p, tau_v, dtau_v = f.tau.at(t)
            np.testing.assert_allclose(
                tau_p, np.array(b) + 2 * math.sin(0.5 * t) * np.array(w), atol=1e-14
            )
            np.testing.assert_allclose(tau_v, math.cos(0.5 * t) * np.array(w), atol=1e-14)
            np.testing.assert_allclose(dtau_v, -0.5 * math.sin(0.5 * t) * np.array(w), atol=1e-14)
    # the ring of agents 2-4 breathes between radius 6 and 10
    radii = [
        np.linalg.norm(sc.followers[1].tau.at(t)[0][:2]) for t in np.linspace(0, 4 * math.pi, 201)
    ]
    assert min(radii) == pytest.approx(6.0, abs=1e-9) and max(radii) == pytest.approx(
        10.0, abs=1e-9
    )


@pytest.mark.fast
def test_offset_derivatives_are_consistent() -> None:
    sc = load_scenario("paper-example-2")
    h = 1e-5
    for f in sc.followers:
        for t in (0.3, 5.0, 33.3):
            p_lo, v_lo, _ = map(np.array, f.tau.at(t - h))
            p_hi, v_hi, _ = map(np.array, f.tau.at(t + h))
            _, v, a = f.tau.at(t)
            np.testing.assert_allclose((p_hi - p_lo) / (2 * h), v, atol=1e-8)
            np.testing.assert_allclose((v_hi - v_lo) / (2 * h), a, atol=1e-8)


@pytest.mark.fast
def test_defaults(example1_raw: dict[str, Any]) -> None:
    for key in ("run",):
        del example1_raw[key]
    for key in ("eps1", "eps2", "ca", "cp", "chattering_free"):
        del example1_raw["control"][key]
    del example1_raw["field"]["mu"]
    del example1_raw["followers"][1]["v"]
    sc = scenario_from_dict(example1_raw)
    assert (sc.run.dt, sc.run.T, sc.run.seed, sc.run.integrator) == (0.01, 60.0, 0, "euler")
    assert (sc.run.on_agent_loss, sc.run.loss_deadline_s, sc.run.join_timeout_s) == (
        "abort",
        2.0,
        10.0,
    )
    law = sc.law
    assert (law.eps1, law.eps2, law.ca, law.cp, law.chattering_free, law.k3_deadband, law.mu) == (
        2.0,
        2.0,
        True,
        True,
        True,
        0.0,
        0.1,
    )
    assert sc.followers[1].v == (0.0, 0.0)


# --------------------------------------------------------------------------------------------
# Overrides (--set)
# --------------------------------------------------------------------------------------------


@pytest.mark.fast
def test_overrides_dotted_paths() -> None:
    sc = load_scenario(
        "paper-example-1",
        [
            "control.ca=false",
            "run.dt=0.005",
            "followers.2.p=[0, 1]",
            "followers.3.p.2=7.5",
            "topology.edges.1=[1, 4]",
            "run.integrator=exact",  # a bare string (not a TOML literal) is taken as is
            'description="quoted"',
            "leader.input.kind=zero",
        ],
    )
    assert sc.law.ca is False and sc.law.cp is True
    assert sc.run.dt == 0.005 and sc.run.ticks == 12000 and sc.law.dt == 0.005
    assert sc.followers[1].p == (0.0, 1.0)
    assert sc.followers[2].p == (-2.0, 7.5)
    assert (1, 4) in sc.topology.edges and (1, 2) not in sc.topology.edges
    assert sc.run.integrator == "exact" and sc.description == "quoted"
    # the original is untouched
    assert load_scenario("paper-example-1").followers[1].p == (0.0, 2.0)


@pytest.mark.fast
def test_overrides_on_a_scenario_object() -> None:
    sc = load_scenario("paper-example-1")
    again = load_scenario(sc, ["control.cp=false"])
    assert again.law.cp is False and sc.law.cp is True
    assert load_scenario(sc) is sc


@pytest.mark.fast
def test_override_errors() -> None:
    with pytest.raises(
        ScenarioError, match=r"control\.caa: unknown key \(did you mean control\.ca\?\)"
    ):
        load_scenario("paper-example-1", ["control.caa=false"])
    with pytest.raises(ScenarioError, match=r": nosuch: unknown key"):
        load_scenario("paper-example-1", ["nosuch.x=1"])
    with pytest.raises(ScenarioError, match=r"--set control\.ca: expected KEY=VALUE"):
        load_scenario("paper-example-1", ["control.ca"])
    with pytest.raises(
        ScenarioError, match=r"--set followers\.9: index '9' out of range 1\.\.5 \(1-based\)"
    ):
        load_scenario("paper-example-1", ["followers.9.p=[0, 0]"])
    with pytest.raises(ScenarioError, match=r"--set followers\.0: index '0' out of range"):
        load_scenario("paper-example-1", ["followers.0.p=[0, 0]"])
    with pytest.raises(ScenarioError, match=r"--set run\.dt\.x: run\.dt is a value, not a table"):
        load_scenario("paper-example-1", ["run.dt.x=1"])
    with pytest.raises(
        ScenarioError, match=r"--set run\.dt\.x\.y: run\.dt is a value, not a table"
    ):
        load_scenario("paper-example-1", ["run.dt.x.y=1"])
    with pytest.raises(
        ScenarioError, match=r"control\.ca: expected true or false, got string 'yes'"
    ):
        load_scenario("paper-example-1", ["control.ca=yes"])


# --------------------------------------------------------------------------------------------
# Validation errors, each by its message
# --------------------------------------------------------------------------------------------


@pytest.mark.fast
def test_missing_keys(example1_raw: dict[str, Any]) -> None:
    raw = dict(example1_raw)
    del raw["control"]["k1"]
    refused(raw, r"^bad\.toml: control\.k1: missing key$")


@pytest.mark.fast
@pytest.mark.parametrize(
    "path, key",
    [
        (("dim",), "dim"),
        (("control",), "control"),
        (("field", "R_out"), "field.R_out"),
        (("topology", "edges"), "topology.edges"),
        (("topology", "leader_links"), "topology.leader_links"),
        (("leader", "p"), "leader.p"),
        (("followers",), "followers"),
    ],
)
def test_missing_key_named(example1_raw: dict[str, Any], path: tuple[str, ...], key: str) -> None:
    node: Any = example1_raw
    for part in path[:-1]:
        node = node[part]
    del node[path[-1]]
    refused(example1_raw, rf"^bad\.toml: {re.escape(key)}: missing key$")


@pytest.mark.fast
def test_missing_key_in_a_follower(example1_raw: dict[str, Any]) -> None:
    del example1_raw["followers"][3]["tau"]
    refused(example1_raw, r"^bad\.toml: followers\.4\.tau: missing key$")


@pytest.mark.fast
@pytest.mark.parametrize(
    "where, key, hint",
    [
        (("control",), "caa", "control.ca"),
        (("field",), "r_bra", "field.r_bar"),
        ((), "dimm", "dim"),
        (("run",), "dtt", "run.dt"),
    ],
)
def test_unknown_key_typo(
    example1_raw: dict[str, Any], where: tuple[str, ...], key: str, hint: str
) -> None:
    node: Any = example1_raw
    for part in where:
        node = node[part]
    node[key] = 1
    full = ".".join((*where, key))
    refused(
        example1_raw,
        rf"^bad\.toml: {re.escape(full)}: unknown key \(did you mean {re.escape(hint)}\?\)$",
    )


@pytest.mark.fast
def test_unknown_key_without_hint(example1_raw: dict[str, Any]) -> None:
    example1_raw["followers"][0]["colour"] = "red"
    refused(example1_raw, r"followers\.1\.colour: unknown key")


@pytest.mark.fast
@pytest.mark.parametrize(
    "edit, match",
    [
        (
            lambda r: r["followers"][1].__setitem__("p", [0.0, 1.0, 2.0]),
            r"followers\.2\.p: expected a vector of 2 numbers \(dim = 2\), got 3",
        ),
        (
            lambda r: r["leader"].__setitem__("v", [1.5]),
            r"leader\.v: expected a vector of 2 numbers \(dim = 2\), got 1",
        ),
        (
            lambda r: r["followers"][4].__setitem__("tau", [1.0, 2.0, 3.0]),
            r"followers\.5\.tau: expected a vector of 2 numbers",
        ),
        (
            lambda r: r.__setitem__("dim", 3),
            r"followers\.1\.p: expected a vector of 3 numbers \(dim = 3\), got 2",
        ),
        (
            lambda r: r["followers"][0].__setitem__("p", 1.0),
            r"followers\.1\.p: expected a vector of 2 numbers, got number 1\.0",
        ),
        (
            lambda r: r["followers"][0].__setitem__("p", [1.0, "x"]),
            r"followers\.1\.p\[2\]: expected a number, got string 'x'",
        ),
    ],
)
def test_vector_of_the_wrong_shape(example1_raw: dict[str, Any], edit: Any, match: str) -> None:
    edit(example1_raw)
    refused(example1_raw, match)


NAN_INF = [
    ("field", "mu = 0.1", "mu = nan", r"field\.mu: must be a finite number, got nan"),
    ("control", "k2 = -0.3", "k2 = -inf", r"control\.k2: must be a finite number, got -inf"),
    ("run", "T = 60.0", "T = inf", r"run\.T: must be a finite number, got inf"),
    (
        "followers",
        "p = [0.0, 2.0]",
        "p = [0.0, +inf]",
        r"followers\.2\.p\[2\]: must be a finite number, got inf",
    ),
]


def _example1_text() -> str:
    return (Path(load_scenario("paper-example-1").source)).read_text(encoding="utf-8")


@pytest.mark.fast
@pytest.mark.parametrize("table, old, new, match", NAN_INF, ids=[x[2] for x in NAN_INF])
def test_non_finite_numbers_in_toml(
    tmp_path: Path, table: str, old: str, new: str, match: str
) -> None:
    text = _example1_text()
    assert old in text
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace(old, new, 1), encoding="utf-8")
    with pytest.raises(ScenarioError, match=match) as info:
        load_scenario(bad)
    assert str(info.value).startswith(f"{bad}: "), str(info.value)


@pytest.mark.fast
def test_non_finite_in_an_override() -> None:
    with pytest.raises(ScenarioError, match=r"run\.dt: must be a finite number, got nan"):
        load_scenario("paper-example-1", ["run.dt=nan"])


@pytest.mark.fast
@pytest.mark.parametrize(
    "changes, key, message",
    [
        ({"r_out": 2.0}, "r_out", "must be greater than 2 * field.r"),
        ({"r": 2.5}, "r_out", "must be greater than 2 * field.r"),
        ({"r_bar": 5.0}, "r_bar", "must be greater than field.r_out"),
        ({"r_bar": 4.0}, "r_bar", "must be greater than field.r_out"),
        ({"R_in": 32.0}, "R_in", "must be greater than field.R_t"),
        ({"R_t": 36.0}, "R_in", "must be greater than field.R_t"),
        ({"R_out": 35.0}, "R_out", "must be greater than field.R_in"),
        ({"R_out": 20.0}, "R_out", "must be greater than field.R_in"),
    ],
)
def test_radii_out_of_order(
    example1_raw: dict[str, Any], changes: dict[str, float], key: str, message: str
) -> None:
    example1_raw["field"].update(changes)
    err = refused(
        example1_raw, rf"^bad\.toml: field\.{key}: {re.escape(message)} \(radii must satisfy"
    )
    assert "2r < r_out < r_bar and R_t < R_in < R_out" in str(err)


@pytest.mark.fast
@pytest.mark.parametrize(
    "key, value, match",
    [
        ("r", 0.0, r"field\.r: must be > 0, got 0\.0"),
        ("mu", 0.0, r"field\.mu: must be > 0"),
        ("delta_ca", -1.0, r"field\.delta_ca: must be > 0"),
    ],
)
def test_field_positive(example1_raw: dict[str, Any], key: str, value: float, match: str) -> None:
    example1_raw["field"][key] = value
    refused(example1_raw, match)


@pytest.mark.fast
def test_topology_not_connected(example1_raw: dict[str, Any]) -> None:
    example1_raw["topology"]["edges"] = [[1, 2], [2, 3], [4, 5]]
    refused(
        example1_raw,
        r"^bad\.toml: topology\.edges: the follower graph is not connected \(Assumption 1\): "
        r"followers 4, 5 cannot be reached from follower 1$",
    )
    example1_raw["topology"]["edges"] = []
    refused(
        example1_raw, r"topology\.edges: the follower graph is not connected.*followers 2, 3, 4, 5"
    )


@pytest.mark.fast
def test_topology_empty_leader_links(example1_raw: dict[str, Any]) -> None:
    example1_raw["topology"]["leader_links"] = []
    refused(
        example1_raw,
        r"^bad\.toml: topology\.leader_links: "
        r"at least one follower must hear the leader \(Assumption 1\)",
    )


@pytest.mark.fast
@pytest.mark.parametrize(
    "edges, links, match",
    [
        (
            [[1, 2], [1, 3], [2, 7]],
            [1],
            r"topology\.edges\[3\]: names follower 7, but followers are 1\.\.5",
        ),
        ([[0, 1]], [1], r"topology\.edges\[1\]: names follower 0, but followers are 1\.\.5"),
        (
            [[1, 2], [2, 2]],
            [1],
            r"topology\.edges\[2\]: a follower cannot be its own neighbour \(2\)",
        ),
        ([[1, 2], [2, 1]], [1], r"topology\.edges\[2\]: edge 1-2 is listed twice"),
        (
            [[1, 2, 3]],
            [1],
            r"topology\.edges\[1\]: expected a pair of follower ids \[i, j\], got \[1, 2, 3\]",
        ),
        (
            [[1, 2], [1, 3], [2, 4], [3, 5]],
            [6],
            r"topology\.leader_links: names follower 6, but followers are 1\.\.5",
        ),
        (
            [[1, 2], [1, 3], [2, 4], [3, 5]],
            [1, 1],
            r"topology\.leader_links: follower 1 is listed twice",
        ),
    ],
)
def test_topology_bad_ids(
    example1_raw: dict[str, Any], edges: list[Any], links: list[Any], match: str
) -> None:
    example1_raw["topology"]["edges"] = edges
    example1_raw["topology"]["leader_links"] = links
    refused(example1_raw, match)


@pytest.mark.fast
@pytest.mark.parametrize(
    "run, match",
    [
        ({"dt": 0.0}, r"^bad\.toml: run\.dt: must be > 0, got 0\.0$"),
        ({"dt": -0.01}, r"^bad\.toml: run\.dt: must be > 0, got -0\.01$"),
        (
            {"dt": 0.01, "T": 60.005},
            r"^bad\.toml: run\.T: must be a whole multiple of run\.dt = 0\.01, got 60\.005$",
        ),
        ({"dt": 0.03, "T": 1.0}, r"run\.T: must be a whole multiple of run\.dt"),
        ({"dt": 0.01, "T": 0.004}, r"run\.T: must be a whole multiple of run\.dt"),
        ({"dt": 0.01, "T": 0.0}, r"run\.T: must be > 0"),
        ({"integrator": "rk4"}, r"run\.integrator: 'rk4' is not one of euler, exact"),
        ({"seed": -1}, r"run\.seed: must be >= 0"),
        ({"seed": 1.5}, r"run\.seed: expected an integer, got number 1\.5"),
    ],
)
def test_run_table(example1_raw: dict[str, Any], run: dict[str, Any], match: str) -> None:
    example1_raw["run"].update(run)
    refused(example1_raw, match)


@pytest.mark.fast
def test_dt_multiples_accepted(example1_raw: dict[str, Any]) -> None:
    for dt, T, ticks in (
        (0.001, 60.0, 60000),
        (0.005, 60.0, 12000),
        (0.1, 0.3, 3),
        (0.01, 0.01, 1),
    ):
        example1_raw["run"].update(dt=dt, T=T)
        assert scenario_from_dict(example1_raw).run.ticks == ticks


@pytest.mark.fast
@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda r: r.__setitem__("dim", 4), r"^bad\.toml: dim: must be 2 or 3, got 4$"),
        (lambda r: r.__setitem__("dim", True), r"dim: expected an integer, got boolean true"),
        (
            lambda r: r["control"].__setitem__("ca", 1),
            r"control\.ca: expected true or false, got number 1",
        ),
        (lambda r: r["control"].__setitem__("k3", -1.0), r"control\.k3: must be >= 0"),
        (
            lambda r: r["control"].__setitem__("k3_deadband", -0.1),
            r"control\.k3_deadband: must be >= 0",
        ),
        (
            lambda r: r["leader"].__setitem__("input", {"kind": "jet"}),
            r"leader\.input\.kind: 'jet' is not one of zero, sinusoid, piecewise, waypoints",
        ),
        (
            lambda r: r["leader"].__setitem__("input", {"kind": "zero", "const": [1, 2]}),
            r"leader\.input\.const: unknown key",
        ),
        (
            lambda r: r["leader"].__setitem__(
                "input",
                {
                    "kind": "piecewise",
                    "segments": [{"t": 1.0, "u": [0, 0]}, {"t": 0.5, "u": [0, 0]}],
                },
            ),
            r"leader\.input\.segments\.2\.t: times must increase, got 0\.5 after 1\.0",
        ),
        (
            lambda r: r["leader"].__setitem__(
                "input", {"kind": "waypoints", "points": [{"t": 0.0, "p": [0, 0]}], "u_max": 0}
            ),
            r"leader\.input\.u_max: must be > 0",
        ),
        (
            lambda r: r.__setitem__("followers", []),
            r"followers: expected one or more \[\[followers\]\] tables",
        ),
        (lambda r: r.__setitem__("field", 3), r"field: expected a table, got number 3"),
        (
            lambda r: r["followers"][1].__setitem__(
                "tau", {"const": [0, 0], "terms": [{"amp": [1, 0]}]}
            ),
            r"followers\.2\.tau\.terms\.1\.omega: missing key",
        ),
    ],
)
def test_other_errors(example1_raw: dict[str, Any], edit: Any, match: str) -> None:
    edit(example1_raw)
    refused(example1_raw, match)


@pytest.mark.fast
def test_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match=r"nosuch\.toml: \(file\): no such file"):
        load_scenario(tmp_path / "nosuch.toml")
    with pytest.raises(
        ScenarioError,
        match=(
            r"paper-example-3: \(scenario\): "
            r"neither a file nor a shipped scenario \(did you mean paper-example-"
        ),
    ):
        load_scenario("paper-example-3")
    broken = tmp_path / "broken.toml"
    broken.write_text("dim = [1,\n", encoding="utf-8")
    with pytest.raises(ScenarioError, match=r"broken\.toml: \(toml\): not valid TOML"):
        load_scenario(broken)


@pytest.mark.fast
def test_extends(tmp_path: Path) -> None:
    child = tmp_path / "child.toml"
    child.write_text(
        'extends = "paper-example-1"\n[control]\nca = false\n[run]\nT = 1.0\n', encoding="utf-8"
    )
    sc, base = load_scenario(child), load_scenario("paper-example-1")
    assert sc.name == "child" and sc.law.ca is False and sc.run.ticks == 100
    assert (
        sc.law.k1 == base.law.k1 and sc.followers == base.followers and sc.topology == base.topology
    )
    loop = tmp_path / "loop.toml"
    loop.write_text('extends = "loop.toml"\n', encoding="utf-8")
    with pytest.raises(ScenarioError, match=r"loop\.toml: extends: .*extends itself \(a cycle\)"):
        load_scenario(loop)


@pytest.mark.fast
def test_every_key_of_the_shipped_files_is_known() -> None:
    """The validator reads every key it accepts: a full round trip of a shipped file."""
    for name in shipped_scenarios():
        sc = load_scenario(name)
        again = scenario_from_dict(sc.raw, source=sc.source)
        assert again == sc


# --------------------------------------------------------------------------------------------
# The same errors through the CLI: exit code 2, one line on stderr naming file and key
# --------------------------------------------------------------------------------------------


def _one_line_error(proc: Any) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    if (
        "--json" in proc.args
    ):  # stdout: the failure's result row, one strict JSON line (docs/results.md)
        import json

        rows = proc.stdout.splitlines()
        assert len(rows) == 1, proc.stdout
        row = json.loads(rows[0], parse_constant=lambda c: pytest.fail(f"{c} in the row"))
        assert row["exit_code"] == 2 and lines[0] == f"formation: error: {row['error']}", (
            row,
            lines,
        )
    else:
        assert proc.stdout == "", proc.stdout
    return lines[0]


CLI_CASES = [
    ("missing", "k1 = -1.0\n", "", "control.k1: missing key"),
    ("typo", "ca = true\n", "caa = true\n", "control.caa: unknown key (did you mean control.ca?)"),
    ("nan", "mu = 0.1", "mu = nan", "field.mu: must be a finite number, got nan"),
    ("radii", "r_bar = 6.0", "r_bar = 4.0", "field.r_bar: must be greater than field.r_out"),
    (
        "cut",
        "edges = [[1, 2], [1, 3], [2, 3], [2, 4], [3, 5], [4, 5]]",
        "edges = [[1, 2], [1, 3], [2, 3]]",
        "topology.edges: the follower graph is not connected",
    ),
    (
        "ghost",
        "edges = [[1, 2], [1, 3], [2, 3], [2, 4], [3, 5], [4, 5]]",
        "edges = [[1, 2], [1, 3], [2, 3], [2, 4], [3, 5], [4, 5], [5, 6]]",
        "topology.edges[7]: names follower 6, but followers are 1..5",
    ),
    ("dt", "dt = 0.01", "dt = 0.0", "run.dt: must be > 0"),
]


@pytest.mark.processes
@pytest.mark.parametrize("case, old, new, message", CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_cli_refuses_bad_file(
    formation: Any, tmp_path: Path, case: str, old: str, new: str, message: str
) -> None:
    text = _example1_text()
    assert old in text
    bad = tmp_path / f"{case}.toml"
    bad.write_text(text.replace(old, new, 1), encoding="utf-8")
    line = _one_line_error(formation("simulate", bad, "--json"))
    assert line.startswith("formation: error: ") and str(bad) in line, line
    assert message in line, line


@pytest.mark.processes
def test_cli_refuses_unknown_set_key(formation: Any) -> None:
    line = _one_line_error(formation("simulate", "paper-example-1", "--set", "control.caa=false"))
    assert "paper-example-1.toml: control.caa: unknown key" in line, line
    line = _one_line_error(formation("simulate", "--set", "run.T=60.005"))
    assert "paper-example-1.toml: run.T: must be a whole multiple of run.dt" in line, line


@pytest.mark.processes
def test_cli_refuses_bad_flag(formation: Any) -> None:
    line = _one_line_error(formation("simulate", "paper-example-1", "--bogus"))
    assert "unrecognized arguments: --bogus" in line, line
    line = _one_line_error(formation("simulate", "no-such-scenario"))
    assert "no-such-scenario: (scenario): neither a file nor a shipped scenario" in line, line
