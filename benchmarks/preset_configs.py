"""Every preset's resolved config for every task, and every stored run's config.json as this install reads it, as
one JSON file: run it under two installs and compare the files, and a change that must leave what every preset
trains as it was (moving defaults between RunConfig and the preset files) shows any setting it moved.

    OLD/bin/python benchmarks/preset_configs.py /tmp/before.json && .venv/bin/python benchmarks/preset_configs.py \
        /tmp/after.json && python3 -c "import json,sys; a,b=(json.load(open(f)) for f in sys.argv[1:]); \
        print([k for k in a if a[k] != b.get(k)] or 'identical')" /tmp/before.json /tmp/after.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dcrl.core.config import RunConfig
from dcrl.core.envs import TASKS
from dcrl.core.presets import preset_names


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", type=Path, help="the JSON file to write")
    parser.add_argument("--runs", type=Path, nargs="*", default=[Path("benchmarks/results")], help="folders of runs")
    args = parser.parse_args()
    configs: dict[str, object] = {}
    for name in preset_names():
        for task in sorted(TASKS):
            # One thread and the CPU, so that the machine's cores and GPU do not enter the comparison.
            settings = {"env_id": task, "torch_threads": 1, "device": "cpu"}
            configs[f"{name}/{task}"] = RunConfig.from_preset(name, settings).resolved().to_dict()
    for folder in args.runs:
        for path in sorted(folder.glob("*/*/config.json")):
            configs[str(path)] = RunConfig.from_dict(json.loads(path.read_text())).to_dict()
    args.out.write_text(json.dumps(configs, indent=1, sort_keys=True, default=str))
    print(f"{len(configs)} configs written to {args.out}")


if __name__ == "__main__":
    main()
