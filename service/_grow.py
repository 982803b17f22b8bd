"""Compiled (numba) inner loop of RRT-Connect: EXTEND, CONNECT, nearest neighbour and the motion checks.

In service a motion check tests ~5 states (it stops at the first contact), and a call from Python to the
collision kernel costs more in dispatch and glue than those states do to check. ``grow`` runs RRT-Connect's
iterations over a batch of samples drawn beforehand, calling the same compiled tests the checker calls
(``_prepass.prepass``, then ``_pairs.resolve_pairs`` for flagged body pairs), so hundreds of states are
checked per call from Python. Every verdict is the checker's: a motion whose states the compiled tests leave
to FCL (a scene of meshes or primitives near contact) is handed back to Python before the tree changes, and the
planner runs that step with ``CollisionChecker`` itself. Pure function of arrays; see ``service.rrt_connect``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ._numba_cache import drop_stale_of
from ._pairs import resolve_pairs
from ._prepass import prepass_threads

# grow's outcome (the first value it returns)
FOUND = 0  # trees a and b joined: new_a in tree a, new_b in tree b
SAMPLES_USED = 1  # every sample handed in is used
STATES_USED = 2  # the call's state budget is spent (the caller looks at the clock)
ROOM = 3  # a tree may not have room for the next iteration's nodes: the caller grows the arrays
EXTEND_TO_FCL = 4  # sample k's EXTEND has a state the compiled tests leave to FCL; nothing changed yet
CONNECT_TO_FCL = 5  # sample k's EXTEND added new_a to tree a; its CONNECT has such a state

# _motion's verdicts
FREE = 0
BLOCKED = 1
UNDECIDED = 2


@njit(cache=True, nogil=True)
def _nearest(nodes, n, q):
    """Index and Euclidean distance of the node of nodes[:n] (n >= 1) nearest q (the first on a tie)."""
    best = 0
    best_d = np.inf
    for i in range(n):
        acc = 0.0
        for j in range(q.shape[0]):
            t = nodes[i, j] - q[j]
            acc += t * t
        if acc < best_d:
            best_d = acc
            best = i
    return best, np.sqrt(best_d)


@njit(cache=True, nogil=True)
def _check(qs, head, tail, resolve, has_scene, margin, need, hit, poses, threads):
    """The checker's compiled verdict on qs (N, 7) in order, stopping at the first scene contact
    (``CollisionChecker._flags`` with ``stop_on_hit``), the states shared among ``threads`` threads: returns
    (done, flagged) with need[:done] and hit[:done] as ``_flags`` leaves them (pairs resolved; flagged 0 means
    no state needs FCL)."""
    n = qs.shape[0]
    hit[:n] = False
    done, hits, flagged = prepass_threads(qs, *head, hit[:n], *tail, margin, need[:n], poses[:n], True, threads)
    if resolve is not None:  # (a test of the argument alone: numba drops the branch it cannot type)
        if flagged > 0:
            resolve_pairs(poses[:done], need[:done], hit[:done], margin, *resolve, threads)
            flagged = -1
    if not has_scene and flagged != 0:
        nb = margin.shape[1]
        need[:done, :nb] = False
        flagged = -1
    return done, flagged


@njit(cache=True, nogil=True)
def _first_hit(hit, done):
    for k in range(done):
        if hit[k]:
            return k
    return -1


@njit(cache=True, nogil=True)
def _any_need(need, lo, hi):
    for k in range(lo, hi):
        for c in range(need.shape[1]):
            if need[k, c]:
                return True
    return False


@njit(cache=True, nogil=True)
def _segment(q0, q1, res, orders, order_off, qs, at):
    """The states a motion check of q0 -> q1 at ``res`` takes (max-norm steps, the end first, then bisection
    order), written to qs[at:]: returns how many, or -1 when they do not fit the buffers."""
    m = 0.0
    for j in range(q0.shape[0]):
        m = max(m, abs(q1[j] - q0[j]))
    steps = max(1, int(np.ceil(m / res)))
    if steps > order_off.shape[0] - 1 or at + steps > qs.shape[0]:
        return -1
    o = order_off[steps - 1]
    for k in range(steps):
        t = orders[o + k]
        for j in range(q0.shape[0]):
            qs[at + k, j] = q0[j] + t * (q1[j] - q0[j])
    return steps


@njit(cache=True, nogil=True)
def _motion(q0, q1, res, orders, order_off, qs, head, tail, resolve, has_scene, margin, need, hit, poses, threads):
    """``CollisionChecker.motion_valid(q0, q1, res)``: (verdict, states checked)."""
    steps = _segment(q0, q1, res, orders, order_off, qs, 0)
    if steps < 0:
        return UNDECIDED, 0
    done, flagged = _check(qs[:steps], head, tail, resolve, has_scene, margin, need, hit, poses, threads)
    if _first_hit(hit, done) >= 0:  # one contact decides an all-free test
        return BLOCKED, done
    if flagged != 0 and _any_need(need, 0, done):
        return UNDECIDED, done
    return FREE, done


@njit(cache=True, nogil=True)
def _add(nodes, parent, counts, t, q, up):
    i = counts[t]
    nodes[t, i] = q
    parent[t, i] = up
    counts[t] = i + 1
    return i


@njit(cache=True, nogil=True)
def grow(nodes, parent, counts, a, samples, k, step, res, orders, order_off, room, max_states,
         head, tail, resolve, has_scene, margin, qs, need, hit, poses, line_ends, line_counts, threads=1):
    """RRT-Connect's iterations over samples[k:] (M, 7), as ``service.rrt_connect`` runs them in Python.

    nodes (2, cap, 7) and parent (2, cap) int64 hold the two trees, counts (2,) their sizes (updated in place);
    ``a`` is the tree that extends next. Per sample: EXTEND tree a one ``step`` (L2) towards it with the
    motion checked at ``res`` (max-norm, the states in ``orders``' bisection order: fractions of a segment of
    s steps at orders[order_off[s-1]:order_off[s]]); on success CONNECT tree b towards the new node with the
    whole line checked in one pass in order (each step's states as its own motion check takes them) and the
    free steps added; then the trees swap. ``room``: the most nodes one iteration adds to a tree.
    ``max_states``: stop once this many states are checked. Scratch: qs (Q, 7), need (Q, C), hit (Q,),
    poses (Q, 7, 4, 4), line_ends (L, 7), line_counts (L,) int64. ``threads``: each motion check's states are
    shared among this many threads (``CollisionChecker.threads``).

    Returns (outcome, k, a, new_a, new_b, states checked): k the sample the outcome is about (FOUND,
    *_TO_FCL) or the next one to use.
    """
    cap = nodes.shape[1]
    dof = samples.shape[1]
    checked = 0
    new = np.empty(dof)
    while k < samples.shape[0]:
        if checked >= max_states:
            return STATES_USED, k, a, -1, -1, checked
        b = 1 - a
        if counts[a] + room > cap or counts[b] + room > cap:
            return ROOM, k, a, -1, -1, checked
        q = samples[k]
        # EXTEND tree a towards q
        i, d = _nearest(nodes[a], counts[a], q)
        near = nodes[a, i]
        if d <= step:
            new[:] = q
        else:
            for j in range(dof):
                new[j] = near[j] + (q[j] - near[j]) * (step / d)
        verdict, c = _motion(near, new, res, orders, order_off, qs, head, tail, resolve, has_scene, margin,
                             need, hit, poses, threads)
        checked += c
        if verdict == UNDECIDED:
            return EXTEND_TO_FCL, k, a, -1, -1, checked
        if verdict == BLOCKED:
            a = b
            k += 1
            continue
        new_a = _add(nodes, parent, counts, a, new, i)
        target = nodes[a, new_a]
        # CONNECT tree b towards the new node
        i, d = _nearest(nodes[b], counts[b], target)
        near = nodes[b, i]
        new_b = -1
        reached = False
        if d <= step:  # one EXTEND reaches it
            verdict, c = _motion(near, target, res, orders, order_off, qs, head, tail, resolve, has_scene, margin,
                                 need, hit, poses, threads)
            checked += c
            if verdict == UNDECIDED:
                return CONNECT_TO_FCL, k, a, new_a, -1, checked
            if verdict == FREE:
                new_b = _add(nodes, parent, counts, b, target, i)
                reached = True
        else:
            nsteps = int(np.ceil(d / step))
            if nsteps > line_ends.shape[0]:
                return CONNECT_TO_FCL, k, a, new_a, -1, checked
            total = 0
            for s in range(nsteps):
                ts = min((s + 1) * (step / d), 1.0) if s < nsteps - 1 else 1.0
                for j in range(dof):
                    line_ends[s, j] = near[j] + ts * (target[j] - near[j])
                cnt = _segment(near if s == 0 else line_ends[s - 1], line_ends[s], res, orders, order_off, qs, total)
                if cnt < 0:
                    return CONNECT_TO_FCL, k, a, new_a, -1, checked
                line_counts[s] = cnt
                total += cnt
            done, flagged = _check(qs[:total], head, tail, resolve, has_scene, margin, need, hit, poses, threads)
            checked += done
            first = _first_hit(hit, done)
            if first >= 0:
                free = first
                if flagged != 0 and _any_need(need, 0, first):
                    return CONNECT_TO_FCL, k, a, new_a, -1, checked
            else:
                if flagged != 0 and _any_need(need, 0, done):
                    return CONNECT_TO_FCL, k, a, new_a, -1, checked
                free = total
            # steps whose every state is free
            whole = 0
            acc = 0
            for s in range(nsteps):
                acc += line_counts[s]
                if acc > free:
                    break
                whole += 1
            up = i
            for s in range(whole):
                up = new_b = _add(nodes, parent, counts, b, line_ends[s], up)
            reached = whole == nsteps
        if new_b >= 0 and reached:
            return FOUND, k, a, new_a, new_b, checked
        a = b
        k += 1
    return SAMPLES_USED, k, a, -1, -1, checked


# grow and the helpers above carry prepass and resolve_pairs compiled into them: recompile after those change
drop_stale_of(grow, __file__, ["_prepass.py", "_pairs.py"])
