"""Run ``diaphane render`` on damaged copies of one file, in a process of its own.

Usage: ``python fuzz_harness.py INPUT TARGET CASES.json`` where INPUT is what the
command opens (a file or a folder), TARGET the file inside it that is damaged
(the same as INPUT for single files), and CASES a list of damages: ``["cut", n]``
keeps the first n bytes, ``["bytes", offset, hex]`` writes bytes at an offset.

For each case the harness restores TARGET, damages it, records its bytes, runs
the command in-process, and prints one JSON line: the exit status, the lines
written to stderr, and whether the file was left as it was.  A crash or hang
of the reader ends this process, which the test reports; an alarm bounds each
case.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import signal
import sys
import warnings


def main() -> int:
    inp, target, cases_path = sys.argv[1:4]
    with open(cases_path) as f:
        cases = json.load(f)
    with open(target, "rb") as f:
        original = f.read()
    from diaphane.cli import main as cli
    out_png = os.path.join(os.path.dirname(os.path.abspath(cases_path)), "fuzz-out.png")

    def on_alarm(signum, frame):
        raise TimeoutError("hang")

    signal.signal(signal.SIGALRM, on_alarm)
    for case in cases:
        data = bytearray(original)
        if case[0] == "cut":
            data = data[:case[1]]
        else:
            off, raw = case[1], bytes.fromhex(case[2])
            data[off:off + len(raw)] = raw
        with open(target, "wb") as f:
            f.write(data)
        before = hashlib.sha256(data).hexdigest()
        err = io.StringIO()
        signal.alarm(30)
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()), \
                    warnings.catch_warnings():
                rc = cli(["render", inp, "-o", out_png, "--size", "8x8", "-q"])
        except TimeoutError:
            rc = "hang"
        except BaseException as exc:  # a traceback the command let through
            import traceback
            rc = "traceback"
            err.write("".join(traceback.format_exception(exc)))
        finally:
            signal.alarm(0)
        with open(target, "rb") as f:
            after = hashlib.sha256(f.read()).hexdigest()
        print(json.dumps({"case": case, "rc": rc, "stderr": err.getvalue().splitlines(),
                          "unchanged": before == after}), flush=True)
    with open(target, "wb") as f:
        f.write(original)
    return 0


if __name__ == "__main__":
    sys.exit(main())
