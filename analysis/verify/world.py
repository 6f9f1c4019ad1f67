"""``formation replay --verify``, the world: the world's own code re-run on the recorded states.

``check_states``: world states 0..K, each once, of the scenario's shape, tick 0 the scenario's
start (``states``). ``check_world`` drives ``WorldCore`` (sensing, the link model, the
integrator) through the recorded states: tick k's inboxes (``inboxes``) and link states
(``links``) from world/state of tick k, u(k) as the world took it from the outs
(``controls``), and world state k+1 from state k (``integration``); a rejoin's estimates are its
hello's (``states``). ``check_leader`` re-steps ``LeaderCore`` through the leader's batches as
the world takes them, and holds world/state's p0, v0, u0 to them (``leader``). Every comparison
is to the bit.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from formation.analysis.verify.checks import bits_differ, largest_diff
from formation.analysis.verify.pairing import RunRecord
from formation.contract.messages.lockstep import HELLO, LeaderState, Out, decode_inbox, encode_inbox
from formation.contract.messages.recording import WorldState
from formation.leader.core import LeaderCore
from formation.world.core import WorldCore


def check_states(rec: RunRecord, K: int) -> None:
    """World states 0..K, each once, of the scenario's shape; tick 0 is the scenario's start."""
    t = rec.tally
    n, m, edges = rec.n, rec.dim, len(rec.sc.topology.edges)
    dt = rec.sc.run.dt
    for k in range(K + 1):
        st = rec.states.get(k)
        if st is None:
            t.fail("states", k, f"world/state of tick {k} is not in the log")
        elif st.p.shape != (n, m) or st.link_state.shape != (edges,):
            t.fail(
                "states",
                k,
                f"world/state of tick {k}: {st.p.shape[0]} followers in {st.p.shape[1]}-D and "
                f"{st.link_state.shape[0]} links; the scenario has {n}, {m}-D, {edges}",
            )
            del rec.states[k]
        elif st.t != k * dt:
            t.fail("states", k, f"world/state of tick {k}: t = {st.t!r}, not k dt = {k * dt!r}")
        elif (k > 0) != (st.u_prev is not None):
            t.fail(
                "states",
                k,
                f"world/state of tick {k}: u(k-1) {'missing' if k else 'at tick 0'}",
            )
        else:
            t.ok("states")
    for k in sorted(rec.states):
        if k > K:
            t.fail("states", k, f"world/state of tick {k}: after the run's last tick {K}")
    st0 = rec.states.get(0)
    if st0 is not None:
        start = WorldCore(rec.sc)
        for name in ("p", "v"):
            if bits_differ(getattr(st0, name), getattr(start, name)):
                t.fail("states", 0, f"world/state of tick 0: {name} is not the scenario's start")
            else:
                t.ok("states")


def rejoin_hellos(rec: RunRecord) -> dict[tuple[int, int], Out]:
    """The hello each rejoin brought in: follower i's r-th rejoin is its (r+1)-th process."""
    firsts: dict[int, list[Out]] = {i: [] for i in rec.ids}
    for i in rec.ids:
        seen = set()
        for inst, _seq, msg in rec.outs[i]:
            if inst not in seen and msg.type == HELLO:
                seen.add(inst)
                firsts[i].append(msg)
    out: dict[tuple[int, int], Out] = {}
    for i in rec.ids:
        for r, k in enumerate(rec.rejoins[i], start=1):
            if r < len(firsts[i]):
                out[(i, k)] = firsts[i][r]
            else:
                rec.tally.fail(
                    "states",
                    k,
                    f"follower {i}, tick {k}: it rejoined, but no hello of a new "
                    f"process on agent/{i}/out brought it in",
                )
    st0 = rec.states.get(0)
    if st0 is not None:
        for i in rec.ids:
            if not firsts[i]:
                continue  # (the sequence check names it)
            h = firsts[i][0]
            if bits_differ(st0.p0hat[i - 1], h.p0hat) or bits_differ(st0.v0hat[i - 1], h.v0hat):
                rec.tally.fail(
                    "states",
                    0,
                    f"world/state of tick 0: follower {i}'s estimates are not its "
                    f"hello's (agent/{i}/out seq 0)",
                )
            else:
                rec.tally.ok("states")
    return out


def check_world(rec: RunRecord, K: int) -> None:
    """Drive the world's own core (WorldCore: sensing, link model, integrator) through the
    recorded states: tick k's inboxes and link states from world/state of tick k, and world
    state k+1 from state k, the followers' outs and the leader's state."""
    t = rec.tally
    core = WorldCore(rec.sc)
    hellos = rejoin_hellos(rec)
    for k in range(K + 1):
        st = rec.states.get(k)
        if st is None:
            return  # (the states check names it); the link model's draws cannot continue
        core.k = k
        core.p, core.v = st.p.copy(), st.v.copy()
        core.p0hat, core.v0hat = st.p0hat.copy(), st.v0hat.copy()
        for (i, kk), h in hellos.items():
            if kk == k:  # the world applies a rejoin's estimates before it sends tick k
                core.p0hat[i - 1], core.v0hat[i - 1] = h.p0hat, h.v0hat
        core.active = st.active.copy()
        if k == K:
            if not rec.aborted:  # the world's last observation (formation run's last row)
                compare_links(rec, k, core.observe(), core.leader_up, st)
            return
        boxes = core.inboxes(st.p0, st.v0)
        compare_links(rec, k, core.edge_state, core.leader_up, st)
        for idx, i in enumerate(rec.ids):
            logged = rec.inboxes[i].get(k)
            box = boxes[idx]
            if logged is None or box is None:
                continue  # (pairing and coverage name it)
            want = encode_inbox(box, logged[1])
            if want == logged[0]:
                t.ok("inboxes")
                continue
            a, b = (
                decode_inbox(want, rec.dim),
                decode_inbox(logged[0], rec.dim),
            )
            field = next(
                (
                    f
                    for f in (
                        "p",
                        "v",
                        "ca_rows",
                        "leader",
                        "links",
                        "delayed",
                        "true_p",
                        "true_v",
                        "noise_p",
                        "noise_v",
                    )
                    if getattr(a, f) != getattr(b, f)
                ),
                "encoding",
            )
            t.fail(
                "inboxes",
                k,
                f"follower {i}, tick {k} (world/to/{i} seq {logged[1]}): its inbox is not "
                f"what the world's sensing and link model give from world/state of tick "
                f"{k} ({field} differs)",
            )
        nxt = rec.states.get(k + 1)
        if nxt is None:
            return
        # u(k) and the estimates the world takes from the outs (world/node.py: take_answers)
        u = np.zeros((rec.n, rec.dim))
        p0hat, v0hat = core.p0hat.copy(), core.v0hat.copy()
        for idx, i in enumerate(rec.ids):
            if not rec.used[k, idx]:
                continue
            out = rec.out_at.get((i, k))
            if out is not None:
                u[idx], p0hat[idx], v0hat[idx] = out.u, out.p0hat, out.v0hat
        bad = [
            idx
            for idx in range(rec.n)
            if nxt.u_prev is not None and bits_differ(nxt.u_prev[idx], u[idx])
        ]
        if bad:
            i = rec.ids[bad[0]]
            whose = (
                f"its out's (agent/{i}/out of tick {k})"
                if rec.used[k, bad[0]]
                else f"0 (the world had no answer of it for tick {k})"
            )
            t.fail(
                "controls",
                k + 1,
                f"world/state of tick {k + 1}: u(k) of follower {i} is not {whose}",
            )
        else:
            t.ok("controls")
        core.active = st.active & ~rec.midlost[k]
        core.advance(u, p0hat, v0hat)
        bad_i = None
        for name in ("p", "v", "p0hat", "v0hat"):
            mine, theirs = getattr(core, name), getattr(nxt, name)
            rows = [idx for idx in range(rec.n) if bits_differ(mine[idx], theirs[idx])]
            if rows:
                bad_i = (name, rows[0])
                break
        if bad_i:
            name, idx = bad_i
            t.fail(
                "integration",
                k + 1,
                f"world/state of tick {k + 1}: {name} of follower {rec.ids[idx]} is "
                f"not the world's step from tick {k} (differs by "
                f"{largest_diff(getattr(core, name)[idx], getattr(nxt, name)[idx]):.3g})",
            )
        else:
            t.ok("integration")


def compare_links(rec: RunRecord, k: int, edge_state: Any, leader_up: Any, st: WorldState) -> None:
    if np.array_equal(edge_state, st.link_state) and np.array_equal(leader_up, st.leader_up):
        rec.tally.ok("links")
        return
    edges = list(rec.sc.topology.edges)
    bad = [e for e in range(len(edges)) if edge_state[e] != st.link_state[e]]
    what = (
        f"link {edges[bad[0]][0]}-{edges[bad[0]][1]} is {int(st.link_state[bad[0]])}, the link "
        f"model says {int(edge_state[bad[0]])}"
        if bad
        else "the leader links differ from the link model's"
    )
    rec.tally.fail("links", k, f"world/state of tick {k}: {what}")


def check_leader(rec: RunRecord, K: int) -> None:
    """The leader's states as the world takes them (a batch must start at the first tick not
    held yet), re-stepped with the leader's own core, and world/state's p0, v0, u0 against them."""
    t = rec.tally
    held: dict[int, LeaderState] = {}
    nxt = 0
    for seq, batch in rec.leader_batches:
        if batch[0].k != nxt:
            t.fail(
                "leader",
                batch[0].k,
                f"leader/state seq {seq}: starts at tick {batch[0].k}, the world "
                f"held every tick before {nxt}",
            )
            continue
        for state in batch:
            held[state.k] = state
        nxt = batch[-1].k + 1
    lead = rec.sc.leader
    for k in range(K + 1):
        s = held.get(k)
        if s is None:
            t.fail("leader", k, f"leader/state: no state of tick {k} in the log")
            return
        if k == 0:
            if bits_differ(s.p0, lead.p) or bits_differ(s.v0, lead.v) or s.u0_prev is not None:
                t.fail("leader", 0, "leader/state of tick 0: not the scenario's leader at rest")
            else:
                t.ok("leader")
        if k < K and k + 1 in held:
            core = LeaderCore(rec.sc)
            core.tick = k
            core.p0, core.v0 = (
                np.array(s.p0, dtype=np.float64),
                np.array(s.v0, dtype=np.float64),
            )
            u0 = core.advance()
            s1 = held[k + 1]
            if (
                bits_differ(core.p0, s1.p0)
                or bits_differ(core.v0, s1.v0)
                or s1.u0_prev is None
                or bits_differ(u0, s1.u0_prev)
            ):
                t.fail(
                    "leader",
                    k + 1,
                    f"leader/state of tick {k + 1}: not the leader's step from tick {k}",
                )
            else:
                t.ok("leader")
        st = rec.states.get(k)
        if st is None:
            continue
        if (
            bits_differ(st.p0, s.p0)
            or bits_differ(st.v0, s.v0)
            or (
                k > 0
                and (st.u0_prev is None or s.u0_prev is None or bits_differ(st.u0_prev, s.u0_prev))
            )
        ):
            t.fail(
                "leader",
                k,
                f"world/state of tick {k}: the leader's p0, v0 or u0 are not leader/state's",
            )
        else:
            t.ok("leader")
