"""Time several callables in turn, round after round (the A/B aids' shared loop).

On a shared machine two runs minutes apart can differ by 10-50%; calling each case once per
round, for many rounds, exposes them all to the same noise, so that their ratios hold where the
absolute times do not (``compare_commits.py``, ``peers_interleaved.py``).
"""
import sys
import time


def interleaved(calls: dict, rounds: int, progress: bool = True) -> dict:
    """``{name: [seconds of each round]}`` of ``calls`` (``{name: fn}``), each called once per
    round in their order; with ``progress`` the round is shown on stderr."""
    times = {k: [] for k in calls}
    for r in range(rounds):
        for k, fn in calls.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
        if progress:
            print(f"\rround {r + 1}/{rounds}", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    return times
