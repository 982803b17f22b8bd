"""GANPlan benchmarks: scripts, not tests. Each runs as ``python -m benchmarks.<name>`` or ``ganplan bench <name>``.

    collision    state / motion checks per second, exact FCL vs the fast path (one core)
    perception   640x480 depth frame -> occupancy, p50/p95
    request      per-request overhead: decode, perception, encoding, inference, planning
    planner      plans/s and success at 0.1 s, share of planning time in collision checks
    oracle       Algorithm 1 with ground-truth exemplars vs uniform RRT / RRT-Connect
    run          all of the above

End to end over HTTP, judged by the independent truth (not part of ``run``; they start their own local servers):

    e2e_safety   held-out hard problems: true success, claimed-but-colliding, false refusals
    perception_truth  perception alone on the same problems: missed states, refusals, moves from the start
    table1       the paper's Table I on held-out hard problems (success with CIs, time, length, exemplars, peer, oracle)

In process on the same held-out problems, judged by the truth (not part of ``run``):

    exemplars    generated exemplars free in truth, per ONNX generator (Table I's column without the planning)

Reliability (not part of ``run``; they start their own local servers):

    fuzz         schemathesis, every check, against the published OpenAPI (schema and deep passes)
    load         overload at 1x, 2x, 4x measured capacity; clients that leave
    faults       worker killed / hung, corrupt model, SIGTERM drain, timed

Every script has ``--quick`` (a smoke-sized run), prints the machine it ran on
and writes ``benchmarks/results/<name>[-quick].json`` and ``.md``.
"""

NAMES = ("collision", "perception", "request", "planner", "oracle")
