"""The operator load of ``shaketable bench loop --operator-load``, as a separate process.

``python -m controller.service.bench_load COMMAND_EP TELEMETRY_EP SECONDS [POLLERS SUBS]``:
``POLLERS`` clients (default 20) each call ``status`` in a loop, and ``SUBS`` subscribers
(default 5) connect to the telemetry socket and never read, so the service's publisher meets
full queues.  It runs in its own process, as operator consoles do: its Python work never
competes with the service's for the GIL, only for the CPUs.  Prints one JSON line with the
number of status replies.
"""

from __future__ import annotations

import json
import sys
import threading
import time


def main(argv: list[str]) -> int:
    import zmq

    from controller.service.client import OperatorClient

    cmd_ep, tel_ep, seconds = argv[0], argv[1], float(argv[2])
    n_poll = int(argv[3]) if len(argv) > 3 else 20
    n_sub = int(argv[4]) if len(argv) > 4 else 5
    ctx = zmq.Context()
    subs = []
    for _ in range(n_sub):
        s = ctx.socket(zmq.SUB)
        s.rcvhwm = 1
        s.subscribe(b"")
        s.connect(tel_ep)
        subs.append(s)
    replies = [0] * n_poll
    errors = [0] * n_poll
    end = time.monotonic() + seconds

    def poll(i: int) -> None:
        c = OperatorClient(cmd_ep, timeout_s=2.0, retries=0)
        try:
            while time.monotonic() < end:
                try:
                    c.call("status")
                    replies[i] += 1
                except Exception:
                    errors[i] += 1
        finally:
            c.close()

    threads = [threading.Thread(target=poll, args=(i,), daemon=True) for i in range(n_poll)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(seconds + 10)
    for s in subs:
        s.close(linger=0)
    ctx.term()
    print(json.dumps({"status_replies": sum(replies), "errors": sum(errors),
                      "pollers": n_poll, "subscribers_not_reading": n_sub}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
