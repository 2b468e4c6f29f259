"""Run every benchmark: python -m bench [--quick]."""

import importlib
import pkgutil
import sys

import bench


def main() -> int:
    names = sorted(m.name for m in pkgutil.iter_modules(bench.__path__) if m.name.startswith("bench_"))
    for name in names:
        print(f"== {name}", flush=True)
        module = importlib.import_module(f"bench.{name}")
        module.main(sys.argv[1:])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
