"""Sim versus real: replay the real robot's recorded voltages through both models
(:mod:`cartpole_sim.sim_vs_real`), print the error table and write
``benchmarks/results/sim_vs_real.json``. See docs/sim_vs_real.md for what the numbers mean.
"""
import argparse
import json
import sys
from pathlib import Path

from cartpole_sim import sim_vs_real

RESULTS = Path(__file__).resolve().parent / "results" / "sim_vs_real.json"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, help="the recording (default: "
                        f"${sim_vs_real.DATA_ENV_VAR} or <repo>/data/)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    path = args.data or sim_vs_real.find_data_file()
    if path is None or not path.is_file():
        sys.exit(f"real data not found at {args.data or sim_vs_real.data_file_location()}; "
                 f"pass --data or set {sim_vs_real.DATA_ENV_VAR}")
    report = sim_vs_real.compare_models(sim_vs_real.load_recording(path))
    report["data_file"] = path.name
    print(sim_vs_real.format_report(report))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
