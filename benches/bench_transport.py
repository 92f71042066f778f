"""The transport benchmarks (issue 14), as ``diaphane bench --transport`` runs
them, written where docs/transport.md reads them from: the tables as Markdown
and every row as JSON.

    .venv/bin/python benches/bench_transport.py --input /usr/share/doc/invesalius-examples/examples/Cranium.inv3
    .venv/bin/python benches/bench_transport.py --quick          # the built-in CT phantom, one size, short drags

See python/diaphane/bench_transport.py for what each table measures.
"""

from __future__ import annotations

import argparse
import json
import os

from diaphane import bench_transport as bt

HERE = os.path.dirname(os.path.abspath(__file__))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--input", default=None, help="the volume to turn (default: the built-in CT phantom)")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--no-relay", action="store_true", help="skip the relay table")
    p.add_argument("--out", default=os.path.join(HERE, "results"), help="folder for transport.md / .json")
    a = p.parse_args()
    res = bt.run(a.input, quick=a.quick, relay=not a.no_relay)
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "transport.json"), "w") as fh:
        json.dump(res, fh, indent=2)
    text = bt.markdown(res)
    with open(os.path.join(a.out, "transport.md"), "w") as fh:
        fh.write(text)
    print(text, end="")


if __name__ == "__main__":
    main()
