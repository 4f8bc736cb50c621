"""``sacplanner link``: an impaired TCP link in front of an edge (or any Zenoh endpoint).

    sacplanner link --listen 0.0.0.0:7448 --to 10.0.0.2:7447 --delay-ms 80 --jitter-ms 30 \\
        --loss 0.05 [--bandwidth-mbps 2] [--partition-s 2 --partition-every-s 10]

Robots then connect to tcp/<this host>:7448 instead of the edge. Each impairment takes one
value for both directions or ``UP,DOWN`` (uplink: from the connecting side, the robot, to
``--to``; downlink: back). Delay and jitter are one way: ``--delay-ms 50`` adds about
100 ms to a round trip. What each impairment means over TCP is in
``sacplanner.link.impairment`` (loss: retransmitted after ``--rto-ms``, never dropped).
Prints the link's counts every ``--report-s`` s; Ctrl-C stops it.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading


def register(sub) -> None:
    p = sub.add_parser(
        "link",
        help="an impaired TCP link (delay, jitter, loss, bandwidth, partitions) to an endpoint",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--listen", required=True, metavar="HOST:PORT", help="where robots connect")
    p.add_argument("--to", required=True, metavar="HOST:PORT", help="the edge's endpoint")
    p.add_argument("--delay-ms", type=_pair(float), default=(0.0, 0.0), metavar="MS[,MS]")
    p.add_argument(
        "--jitter-ms",
        type=_pair(float),
        default=(0.0, 0.0),
        metavar="MS[,MS]",
        help="each chunk's delay is uniform in [delay - jitter, delay + jitter]",
    )
    p.add_argument(
        "--loss", type=_pair(float), default=(0.0, 0.0), metavar="P[,P]", help="per chunk, [0, 1)"
    )
    p.add_argument("--rto-ms", type=float, default=200.0, help="retransmission timeout of a loss")
    p.add_argument("--bandwidth-mbps", type=_pair(float), default=None, metavar="MBPS[,MBPS]")
    p.add_argument("--partition-s", type=float, default=0.0, help="outage length, s")
    p.add_argument("--partition-every-s", type=float, default=0.0, help="outage period, s")
    p.add_argument("--seed", type=int, default=0, help="random draws of jitter and loss")
    p.add_argument("--report-s", type=float, default=10.0, help="print counts this often")
    p.set_defaults(func=run)


def _pair(kind):
    def parse(text: str) -> tuple:
        parts = [part.strip() for part in text.split(",")]
        try:
            values = tuple(kind(part) for part in parts)
        except ValueError:
            values = ()
        if len(values) not in (1, 2):
            raise argparse.ArgumentTypeError(f"expected VALUE or UP,DOWN, got {text!r}")
        return values * 2 if len(values) == 1 else values

    return parse


def impairments(args) -> tuple:
    """(uplink, downlink) Impairments from the parsed flags; ValueError for bad values."""
    from sacplanner.link.impairment import Impairment

    bandwidth = args.bandwidth_mbps or (None, None)
    return tuple(
        Impairment(
            delay_s=args.delay_ms[k] / 1000.0,
            jitter_s=args.jitter_ms[k] / 1000.0,
            loss=args.loss[k],
            rto_s=args.rto_ms / 1000.0,
            bandwidth_bps=None if bandwidth[k] is None else bandwidth[k] * 1e6,
            partition_s=args.partition_s,
            partition_every_s=args.partition_every_s,
        )
        for k in (0, 1)
    )


def run(args) -> int:
    from sacplanner.link.proxy import ImpairedLink, parse_address

    try:
        listen, target = parse_address(args.listen), parse_address(args.to)
        uplink, downlink = impairments(args)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    link = ImpairedLink(target, uplink, downlink, listen=listen, seed=args.seed)
    try:
        link.start()
    except OSError as err:
        print(f"error: cannot listen on {args.listen}: {err}", file=sys.stderr)
        return 2
    host, port = link.address
    print(f"link {host}:{port} -> {args.to}", flush=True)
    print(f"  uplink:   {uplink.describe()}", flush=True)
    print(f"  downlink: {downlink.describe()}", flush=True)
    stop = threading.Event()
    try:
        while not stop.wait(args.report_s):
            print(json.dumps(link.stats()), flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        link.stop()
        print(json.dumps(link.stats()), flush=True)
    return 0
