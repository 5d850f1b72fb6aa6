"""``python -m sb3_vsmbrl.benchmark {learn,speed,reevaluate} ARGS``."""

from __future__ import annotations

import sys

USAGE = (
    "usage: python -m sb3_vsmbrl.benchmark {learn,speed,reevaluate} [options]   (add --help after the command for its options)"
)
HELP = f"""{USAGE}

The benchmarks of sb3-vsmbrl (docs/benchmarks.md):

  learn   the paper's learning comparison: SAC and VSMBRL (3 scorings x 2 on-board models) over env ids and seeds,
          then summary.csv, table.md (the paper's Table I beside ours) and learning curves
  speed   throughput (env steps/s against SB3 SAC) and predict() latency
  reevaluate  the checkpoints of finished VSMBRL runs (learn --checkpoints) under other planner settings, beside
          the saved settings and the actor alone, on the same episodes
"""


def main(argv: list[str] | None = None) -> int:
    """Dispatch to the chosen benchmark; each one is imported only when asked for, so neither pays for the other.

    :param argv: ``[COMMAND, *ARGS]``; defaults to ``sys.argv[1:]``
    :return: the command's exit status
    """
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in ("-h", "--help"):
        print(HELP, end="")
        return 0
    if not argv or argv[0] not in ("learn", "speed", "reevaluate"):
        print(USAGE, file=sys.stderr)
        return 2
    command, rest = argv[0], argv[1:]
    if command == "learn":
        from sb3_vsmbrl.benchmark.learn import main as learn_main

        return learn_main(rest)
    if command == "reevaluate":
        from sb3_vsmbrl.benchmark.reevaluate import main as reevaluate_main

        return reevaluate_main(rest)
    from sb3_vsmbrl.benchmark.speed import main as speed_main

    speed_main(rest)
    return 0


if __name__ == "__main__":
    sys.exit(main())
