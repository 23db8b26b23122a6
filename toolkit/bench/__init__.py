"""The bench wing: the core library's benchmarks and the one JSON envelope every benchmark writes.

``read`` (session reading), ``simulate`` (the simulator), ``repair`` (depth repair backends), ``mgp``
(motion-guided propagation) and ``fusion`` (the Bayes grid) live here; ``training.bench`` (the
detector) and ``replay.bench`` (whole replays) stand on the feature packages. Every one returns
:func:`envelope`'s dict, registered under ``semmap bench`` through the ``semmap.bench`` entry points.
"""

from toolkit.bench.envelope import BENCH_SCHEMA, Goal, envelope, set_thread_budget, thread_budget
from toolkit.bench.timing import seconds_per_call

__all__ = ["BENCH_SCHEMA", "Goal", "envelope", "seconds_per_call", "set_thread_budget", "thread_budget"]
