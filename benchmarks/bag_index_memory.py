"""What a recorder's bag writer holds in memory as an hour goes by, for chunk flush periods.

    python benchmarks/bag_index_memory.py [--periods 0.5 2.0] [--minutes 60]

The writer keeps every chunk's index for the summary it writes at close, so its memory
grows with the number of chunks, that is with the flush period. In-process, on a fake
clock: 7 topics (what a system run records) written 20 times a second each for
``--minutes``; the memory Python holds (tracemalloc) after the first 3 minutes (when a
DQN run's replay buffer is full, benchmarks/long_run.py) against the end. Prints one line
per period and writes benchmarks/results/bag_index_memory.json.
"""
import argparse
import os
import tempfile
import tracemalloc

from common import command_line, write_results

from cartpole_sim.contract import pack_float64
from rl_agent.recording.writer import BagWriter

TOPICS, RATE_HZ, SETTLED_S = 7, 20, 180


class FakeClock:
    now = 0.0

    def __call__(self):
        return self.now


def held_after_settling(period, minutes):
    """Bytes allocated by the writer between SETTLED_S and the end of ``minutes``."""
    clock = FakeClock()
    with tempfile.TemporaryDirectory() as folder:
        writer = BagWriter(os.path.join(folder, "bag.mcap"), clock=clock, flush_period=period,
                           fsync=False)
        channels = [writer.add_topic(f"/topic_{i}", "std_msgs/msg/Float64")
                    for i in range(TOPICS)]
        tracemalloc.start()
        settled = 0
        for step in range(int(minutes * 60 * RATE_HZ)):
            clock.now = step / RATE_HZ
            for channel in channels:
                writer.write(channel, pack_float64(1.0), step)
            if step == SETTLED_S * RATE_HZ:
                settled = tracemalloc.get_traced_memory()[0]
        held = tracemalloc.get_traced_memory()[0] - settled
        tracemalloc.stop()
        writer.abandon()
    return held


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--periods", type=float, nargs="+", default=[0.5, 2.0])
    parser.add_argument("--minutes", type=float, default=60.0)
    args = parser.parse_args(argv)
    results = []
    for period in args.periods:
        held = held_after_settling(period, args.minutes)
        results.append({"flush_period_s": period, "held_mb": round(held / 1e6, 3),
                        "per_chunk_bytes": round(held / ((args.minutes * 60 - SETTLED_S)
                                                         / period))})
        print(f"flush period {period:g} s: {held / 1e6:.2f} MB more after {args.minutes:g} min "
              f"than after {SETTLED_S // 60} ({results[-1]['per_chunk_bytes']} B a chunk)")
    write_results("bag_index_memory", {"command": command_line(__file__, argv),
                                       "topics": TOPICS, "rate_hz": RATE_HZ,
                                       "results": results})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
