"""``footholds bench protocol``: codec speed, loopback round trip, sustained publish rate.

The message is a ``FootholdSet`` of 20 footholds with 8 vertices each
(issue 2). Figures:

- ``encode`` / ``decode``: :func:`foothold_api.codec.encode` / ``decode``
  (decode validates everything);
- ``round_trip``: a ``latest_footholds`` request over loopback TCP to a server
  in another process, until the decoded reply is in hand
  (``RequestClient`` -> ``RequestServer``). Per round trip the client builds
  and encodes the ``Request``, sends it and waits; the server decodes and
  validates the request, calls its handler (which returns the same set
  object every time, as the service returns its latest published set until
  the next one) and sends the set's frame; the client decodes and validates
  the set (protocol version 2: the packed foothold table,
  ``foothold_api/PROTOCOL.md``). Two servers differ in one thing:
  ``footholds`` is the service's path, where a reply that is the set last
  encoded in the process (the one the service just published) is sent as
  that frame (``RequestServer(reuse_encoded=True)``, the default), and
  ``footholds_uncached`` encodes the set for every reply
  (``reuse_encoded=False``);
- ``max_sustained_rate_hz``: the highest publish rate (of the ones tried) at
  which a subscriber in another process that decodes every set loses none
  and keeps up over a ``--trial-s`` trial (its publish-to-decoded delay grows
  by less than 5 % of the trial from the first to the last quarter), with
  the default queue bounds (HWM 100 per end). Each trial also reports the
  received rate, the delay statistics, the machine's load, the subscriber's
  CPU time per set (all its threads, and its Python thread) and the rate the
  publisher achieved with its largest lag behind its schedule (it sleeps
  until 0.1 ms before each send time, then spins, and catches up after a
  late wake-up).

Anchors (same run, same object): plain ``pickle`` (``dumps`` + ``loads``, no
validation) for encode / decode; for the round trip, pickle bytes over a bare
ZeroMQ REQ/REP pair (``pickle+zmq``) and over a plain TCP socket
(``pickle+tcp``: no ZeroMQ I/O threads, so one thread wake-up per direction
instead of three); and the same encoded frame as bytes over a bare ZeroMQ
REQ/REP pair, neither encoded per request nor decoded (``bytes+zmq``: what
the transport and the machine cost alone). The four round trips are
interleaved sample by sample, in a seeded random order per sample, so they
see the same load of the shared machine and none always follows the same
other one (a method run right after another finds its caches warmed or
evicted by it). Ratios are anchor / footholds, so a ratio below 1 means the
validated codec is slower than the anchor. Targets: round trip p99 < 1 ms;
>= 1 kHz sustained.

Where the round-trip time goes, per sample and method (same samples as
``round_trip``): ``round_trip_runqueue_wait`` is the time the threads of both
processes (Python and ZeroMQ threads) spent runnable but waiting for a CPU
(``/proc/PID/task/TID/schedstat``; summed over threads, so overlapping waits
count twice), ``round_trip_minus_wait`` the round trip less that wait,
``round_trip_cpu`` their CPU time (including work that overlaps the next
sample). ``over_1ms_without_wait`` counts round trips over 1 ms that stay
over 1 ms after their wait is taken off. The garbage collector's pauses in
both processes (``gc.callbacks``) and the machine's CPU steal fraction
(``/proc/stat``) during the round trips are reported too.

What a round trip spent, and what changed (issue 2, 2026-12-12; the shared
2-core machine at load 1.8 to 6, so figures are indicative). Timed inside
this benchmark's interleaved round trips (``perf_counter`` around each call,
both processes), where every call runs with cold caches: the client's
decode of the set 0.14 - 0.20 ms (0.065 - 0.075 ms back to back), the
server's encode of it 0.05 - 0.07 ms (0.032), its decode of the ``Request``
0.02 - 0.03 ms (0.003), the client's building and encoding of the
``Request`` about 0.02 ms, each ZeroMQ send or receive call 0.01 - 0.04 ms;
no garbage collection, logging or clock call on the path. The rest is the
transport: the bare 9 kB ZeroMQ round trip takes 0.03 ms back to back but
0.17 - 0.22 ms here, six thread wake-ups (client, its I/O thread, the
server's I/O thread and main thread, and back), each dearer from an idle
virtual CPU; under load its p99 is the run-queue wait of those wake-ups (a
few ms at load 5 for every method, ``bytes+zmq`` included). Changes:

- ``RequestServer(reuse_encoded=True)`` (default): a ``FootholdSet`` reply
  that is the set last encoded in the process - the one the service just
  published and answers every ``latest_footholds`` with until the next -
  is sent as that frame (``transport._encode_set``: the same object, an
  equal ``stage_latency_s``, its one mutable field). ``footholds`` is this
  path, ``footholds_uncached`` encodes every reply; same bytes either way.
  The client still decodes and validates every reply in full.
- Receives wait in one blocking ``recv`` under ``RCVTIMEO`` (set only when
  the timeout changes) instead of ``zmq_poll`` + a non-blocking ``recv``:
  about 3 us back to back, within the noise here.
- Codec certificate: the shoelace sums from one gather of the layout's
  index (the same doubles as before, tested), the norm band as two
  reductions; decode 70.9 -> 65.6 us median back to back (interleaved A/B).

A/B against c0b5534, interleaved in one run (load 5.1, n = 2500 each):
round-trip median 0.419 ms (c0b5534), 0.326 (``footholds``), 0.405
(``footholds_uncached``), 0.096 (bare ZeroMQ); p99 5.3, 4.9, 5.3, 4.8 (the
machine's run-queue waits). Measured and not kept: ``copy=False`` receives
(no gain for 9 kB: a ``Frame`` costs what the copy saves), a context with two
I/O threads (0.072 vs 0.070 ms bare), ``ipc://`` (5 us less than TCP, but
the protocol's endpoints are TCP), compiling the certificate with numba
(0.2 s import and 0.6 s first call from its cache in every process that
decodes). Plain TCP saves two of the six wake-ups (0.03 ms at load 6,
0.25 ms on a quiet machine) but is not ZeroMQ: a protocol change. Decoding
the table lazily would only hide its cost from this benchmark, whose client
never reads the footholds.

The full benchmark after these changes (21:15, load 6.7 -> 7.2, n = 2000):
round-trip median / p99 ms ``footholds`` 0.474 / 7.53, ``footholds_uncached``
0.552 / 6.74, ``pickle+zmq`` 0.613 / 6.81, ``pickle+tcp`` 0.467 / 5.57,
``bytes+zmq`` 0.219 / 5.86; less the run-queue wait, p99 0.917, 1.162,
1.325, 0.942, 0.397. The p99 target is missed at that load by every method,
the bare transport included; without the wait ``footholds`` is under 1 ms.
Above ``bytes+zmq`` at the median: 0.255 ms (``footholds``), 0.333
(uncached), against 0.40 before (18:44, load 0.7). 1250 Hz sustained.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import pathlib
import pickle
import socket
import struct
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np
import zmq

from foothold_api import codec
from foothold_api.messages import ConvexFoothold, FootholdSet, Header
from foothold_api.transport import (
    FootholdPublisher,
    FootholdSubscriber,
    RequestClient,
    RequestServer,
)

from .common import BenchReport, stats, time_calls

NAME = "protocol"
#: Largest growth of the publish-to-decode delay over a trial, as a fraction of its length,
#: for the subscriber to count as keeping up.
_KEEP_UP_GROWTH = 0.05
_LEN = struct.Struct("<I")
HELP = "codec encode/decode, loopback round trip and sustained publish rate (vs pickle)"

__all__ = ["NAME", "HELP", "add_arguments", "run", "make_foothold_set"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--footholds", type=int, default=20, help="footholds per set")
    parser.add_argument("--vertices", type=int, default=8, help="vertices per foothold")
    parser.add_argument("--n", type=int, default=2000, help="samples per timing")
    parser.add_argument("--rates", default="250,500,750,1000,1250,1500,2000,3000,4000",
                        help="publish rates to try, Hz (comma-separated, ascending)")
    parser.add_argument("--trial-s", type=float, default=2.0,
                        help="seconds of publishing per rate")
    parser.add_argument("--seed", type=int, default=0)


def make_foothold_set(n_footholds: int, n_vertices: int, seed: int) -> FootholdSet:
    """A seeded set of convex polygons (jittered regular ``n_vertices``-gons, tilted planes)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_footholds):
        ang = (np.arange(n_vertices) + rng.uniform(0, 0.4, n_vertices)) * 2 * np.pi / n_vertices
        r = rng.uniform(0.15, 0.5)
        c = rng.uniform(-1.5, 1.5, 2)
        xy = c + r * np.column_stack([np.cos(ang), np.sin(ang)])
        normal = np.array([*rng.normal(0, 0.1, 2), 1.0])
        out.append(ConvexFoothold.from_polygon(xy, normal, float(rng.uniform(-0.3, 0.3)),
                                               foothold_id=i))
    return FootholdSet(Header(seq=1, stamp_ns=123, frame_id="odom"), tuple(out),
                       map_stamp_ns=100, stage_latency_s={"segment": 0.004, "decompose": 0.01})


# ----------------------------------------------------------------------------- child processes


def _spawn(func: str, *args: object) -> subprocess.Popen[bytes]:
    """Run ``benchmarks.bench_protocol.<func>(*args)`` in a fresh interpreter."""
    root = pathlib.Path(__file__).resolve().parents[1]
    code = f"from footholds_benchmarks.bench_protocol import {func}; {func}(*{args!r})"
    return subprocess.Popen([sys.executable, "-c", code], cwd=root)


def _stop(proc: subprocess.Popen[bytes]) -> None:
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.terminate()
        proc.wait(10)


class _GcTimer:
    """Pauses of the cyclic garbage collector in this process (``gc.callbacks``)."""

    def __init__(self) -> None:
        self.pauses_ms: list[tuple[int, float]] = []
        self._t0 = 0.0
        gc.callbacks.append(self._cb)

    def _cb(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
        else:
            self.pauses_ms.append((int(info["generation"]), (time.perf_counter() - self._t0) * 1e3))

    def stop(self) -> None:
        gc.callbacks.remove(self._cb)


def _reply_server(ep_codec: str, ep_uncached: str, ep_pickle: str, tcp_port: int, n_f: int,
                  n_v: int, seed: int, max_s: float) -> None:
    """Serves ``latest_footholds`` (codec: the frame reused, and encoded per reply) and
    pickle bytes (bare REP, plain TCP).

    On ``quit`` (pickle REP) it answers with its garbage-collector pauses, pickled.
    """
    fs = make_foothold_set(n_f, n_v, seed)
    frame = codec.encode(fs)
    ctx = zmq.Context()
    srv = RequestServer(lambda req: fs, ep_codec, context=ctx)
    unc = RequestServer(lambda req: fs, ep_uncached, context=ctx, reuse_encoded=False)
    raw = ctx.socket(zmq.REP)
    raw.setsockopt(zmq.LINGER, 0)
    raw.bind(ep_pickle)
    lsock = socket.create_connection(("127.0.0.1", tcp_port), timeout=30.0)
    lsock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    lsock.settimeout(None)
    poller = zmq.Poller()
    poller.register(srv.socket, zmq.POLLIN)
    poller.register(unc.socket, zmq.POLLIN)
    poller.register(raw, zmq.POLLIN)
    poller.register(lsock.fileno(), zmq.POLLIN)
    gct = _GcTimer()
    end = time.monotonic() + max_s
    try:
        while time.monotonic() < end:
            ev = dict(poller.poll(100))
            if srv.socket in ev:
                srv.handle_once(0.0)
            if unc.socket in ev:
                unc.handle_once(0.0)
            if raw in ev:
                msg = raw.recv()
                if msg == b"quit":
                    raw.send(pickle.dumps(gct.pauses_ms))
                    break
                if msg == b"bytes":  # the encoded set, encoded once: transport and OS only
                    raw.send(frame)
                    continue
                raw.send(pickle.dumps(fs, protocol=pickle.HIGHEST_PROTOCOL))
            if lsock.fileno() in ev:
                if not lsock.recv(1):
                    break
                blob = pickle.dumps(fs, protocol=pickle.HIGHEST_PROTOCOL)
                lsock.sendall(_LEN.pack(len(blob)) + blob)
    finally:
        gct.stop()
        lsock.close()
        srv.close()
        unc.close()
        raw.close(0)
        ctx.term()


def _publisher(ep_pub: str, ep_ctl: str, n_f: int, n_v: int, seed: int, max_s: float) -> None:
    """Publishes warm-up sets until told ``run RATE N``, then N sets paced at RATE."""
    fs = make_foothold_set(n_f, n_v, seed)
    ctx = zmq.Context()
    pub = FootholdPublisher(ep_pub, context=ctx)  # the service's default queue bound
    ctl = ctx.socket(zmq.REP)
    ctl.setsockopt(zmq.LINGER, 0)
    ctl.bind(ep_ctl)
    warm = codec.encode(FootholdSet(Header(seq=0, frame_id="warmup"), ()))
    span_ns = max_lag_ns = 0
    end = time.monotonic() + max_s
    try:
        while time.monotonic() < end:
            if not ctl.poll(10):
                pub.publish_bytes(warm)
                continue
            cmd = ctl.recv_string().split()
            if cmd[0] == "quit":
                ctl.send_string("bye")
                break
            if cmd[0] == "stats":  # of the last trial: send span (s), largest lag (ms)
                ctl.send_string(f"{span_ns * 1e-9} {max_lag_ns * 1e-6}")
                continue
            rate, n, trial = float(cmd[1]), int(cmd[2]), int(cmd[3])
            # Frames are encoded in advance: encoding must not limit the publish rate.
            # map_stamp_ns carries the trial number, so late markers of a trial are ignored.
            frames = [codec.encode(FootholdSet(Header(seq=i, stamp_ns=i, frame_id="trial"),
                                               fs.footholds, map_stamp_ns=trial))
                      for i in range(n)]
            ctl.send_string("go")
            # Send times follow a fixed schedule from t0 (a late send is followed by a
            # burst that catches up), on the machine-wide monotonic clock, so the
            # subscriber can compute each set's delay from its scheduled send time.
            t0 = time.monotonic_ns()
            period_ns = 1e9 / rate
            max_lag_ns = 0
            for i, data in enumerate(frames):
                target = t0 + int(i * period_ns)
                wait_s = (target - time.monotonic_ns()) * 1e-9
                if wait_s > 2e-4:  # sleep, not spin: the subscriber shares the cores
                    time.sleep(wait_s - 1e-4)
                while (now := time.monotonic_ns()) < target:
                    pass
                max_lag_ns = max(max_lag_ns, now - target)
                pub.publish_bytes(data)
            span_ns = time.monotonic_ns() - t0
            done = codec.encode(FootholdSet(Header(seq=n, stamp_ns=t0, frame_id="done"), (),
                                            map_stamp_ns=trial))
            for _ in range(20):
                pub.publish_bytes(done)
                time.sleep(0.005)
    finally:
        pub.close()
        ctl.close(0)
        ctx.term()


# ----------------------------------------------------------------------------- measurements


def _bound(ctx: zmq.Context[Any]) -> str:
    s = ctx.socket(zmq.REP)
    port = s.bind_to_random_port("tcp://127.0.0.1")
    s.close(0)
    return f"tcp://127.0.0.1:{port}"


class _SchedStat:
    """CPU and run-queue wait time of every thread of some processes (``/proc``).

    ``/proc/PID/task/TID/schedstat`` holds a thread's time on a CPU and its time
    runnable but waiting for one (ns). The calling thread's CPU time comes from
    ``time.thread_time_ns`` (its ``schedstat`` is not current while it runs).
    """

    def __init__(self, pids: list[int]) -> None:
        me = threading.get_native_id()
        self._fds: list[tuple[int, bool]] = []
        for pid in pids:
            for tid in sorted(int(t) for t in os.listdir(f"/proc/{pid}/task")):
                fd = os.open(f"/proc/{pid}/task/{tid}/schedstat", os.O_RDONLY)
                self._fds.append((fd, tid == me))
        self.threads = len(self._fds)

    def read(self) -> tuple[int, int]:
        """(CPU ns, run-queue wait ns) summed over the threads."""
        cpu = wait = 0
        for fd, mine in self._fds:
            run, delay, _ = os.pread(fd, 128, 0).split()
            cpu += time.thread_time_ns() if mine else int(run)
            wait += int(delay)
        return cpu, wait

    def close(self) -> None:
        for fd, _ in self._fds:
            os.close(fd)


def _steal_jiffies() -> tuple[int, int]:
    """(steal, total) CPU jiffies of the machine from ``/proc/stat``."""
    with open("/proc/stat") as f:
        fields = [int(x) for x in f.readline().split()[1:]]
    return fields[7], sum(fields[:8])


def _round_trips(args: argparse.Namespace, report: BenchReport, case: dict[str, Any]) -> None:
    ctx = zmq.Context()
    ep_codec, ep_uncached, ep_pickle = _bound(ctx), _bound(ctx), _bound(ctx)
    listener = socket.create_server(("127.0.0.1", 0))
    proc = _spawn("_reply_server", ep_codec, ep_uncached, ep_pickle, listener.getsockname()[1],
                  args.footholds, args.vertices, args.seed, 300.0)
    try:
        cli = RequestClient(ep_codec, context=ctx)
        cli_unc = RequestClient(ep_uncached, context=ctx)
        raw = ctx.socket(zmq.REQ)
        raw.setsockopt(zmq.LINGER, 0)
        raw.connect(ep_pickle)
        listener.settimeout(60.0)
        tcp, _ = listener.accept()
        tcp.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        tcp.settimeout(None)
        ref = make_foothold_set(args.footholds, args.vertices, args.seed)
        for c in (cli, cli_unc):
            got = c.request("latest_footholds", timeout_s=1.0, retries=60)  # start-up
            if got != ref:
                raise RuntimeError("round trip returned a different FootholdSet")

        def codec_rt() -> None:
            cli.request("latest_footholds", timeout_s=5.0)

        def uncached_rt() -> None:
            cli_unc.request("latest_footholds", timeout_s=5.0)

        def pickle_rt() -> None:
            raw.send(b"get")
            pickle.loads(raw.recv())

        def tcp_rt() -> None:
            tcp.sendall(b"g")
            (n,) = _LEN.unpack(_recv_exact(tcp, _LEN.size))
            pickle.loads(_recv_exact(tcp, n))

        def bytes_rt() -> None:
            raw.send(b"bytes")
            raw.recv()

        methods = {"footholds": codec_rt, "footholds_uncached": uncached_rt,
                   "pickle+zmq": pickle_rt, "pickle+tcp": tcp_rt, "bytes+zmq": bytes_rt}
        for fn in methods.values():
            for _ in range(50):
                fn()
        # Threads of both processes (main and ZeroMQ I/O threads), found after start-up.
        sched = _SchedStat([os.getpid(), proc.pid])
        rt: dict[str, list[float]] = {m: [] for m in methods}
        cpu: dict[str, list[float]] = {m: [] for m in methods}
        wait: dict[str, list[float]] = {m: [] for m in methods}
        gc_hits = {m: 0 for m in methods}
        gct = _GcTimer()
        steal0 = _steal_jiffies()
        # Interleaved, so that the methods see the same load of the shared machine, in a
        # seeded random order per sample, so that none always runs right after the same
        # other one (whose code and data it would find warm or evicted in the caches).
        order = list(methods.items())
        rng = np.random.default_rng(args.seed)
        for _ in range(args.n):
            for k in rng.permutation(len(order)):
                name, fn = order[k]
                n_gc = len(gct.pauses_ms)
                c0, w0 = sched.read()
                t0 = time.perf_counter()
                fn()
                t1 = time.perf_counter()
                c1, w1 = sched.read()
                rt[name].append((t1 - t0) * 1e3)
                cpu[name].append((c1 - c0) * 1e-6)
                wait[name].append((w1 - w0) * 1e-6)
                gc_hits[name] += len(gct.pauses_ms) > n_gc
        steal1 = _steal_jiffies()
        gct.stop()
        sched.close()
        raw.send(b"quit")
        server_gc = pickle.loads(raw.recv()) if raw.poll(5000) else []
        for name in methods:
            r, w = np.array(rt[name]), np.array(wait[name])
            report.add_stats(case, name, "round_trip", "ms", r)
            report.add_stats(case, name, "round_trip_cpu", "ms", cpu[name])
            report.add_stats(case, name, "round_trip_runqueue_wait", "ms", w)
            report.add_stats(case, name, "round_trip_minus_wait", "ms", r - w)
            report.add_value(case, name, "round_trips_over_1ms", "1", int((r > 1.0).sum()))
            report.add_value(case, name, "over_1ms_without_wait", "1",
                             int(((r > 1.0) & (r - w > 1.0)).sum()))
            report.add_value(case, name, "round_trips_with_gc", "1", gc_hits[name])
        for who, pauses in (("client", gct.pauses_ms), ("server", server_gc)):
            ms = [p for _, p in pauses]
            report.add_value(case, who, "gc_pauses", "1", len(ms))
            report.add_value(case, who, "gc_pause_max", "ms", max(ms, default=0.0))
            report.add_value(case, who, "gc_pause_total", "ms", sum(ms))
        d_steal, d_total = steal1[0] - steal0[0], steal1[1] - steal0[1]
        report.add_value(case, "machine", "cpu_steal_fraction", "1",
                         d_steal / d_total if d_total else 0.0)
        report.params["round_trip_threads_sampled"] = sched.threads
        for ours in ("footholds", "footholds_uncached"):
            for anchor in ("pickle+zmq", "pickle+tcp", "bytes+zmq"):
                report.add_ratio(case, f"{anchor}/{ours} median round_trip",
                                 float(np.median(rt[anchor]) / np.median(rt[ours])))
                report.add_ratio(case, f"{anchor}/{ours} p99 round_trip",
                                 float(np.percentile(rt[anchor], 99)
                                       / np.percentile(rt[ours], 99)))
        cli.close()
        cli_unc.close()
        raw.close(0)
        tcp.close()
    finally:
        listener.close()
        _stop(proc)
        ctx.destroy(linger=0)


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise RuntimeError("reply server closed the connection")
        buf += chunk
    return bytes(buf)


def _sustained(args: argparse.Namespace, report: BenchReport, case: dict[str, Any]) -> None:
    rates = [float(r) for r in args.rates.split(",") if r.strip()]
    ctx = zmq.Context()
    ep_pub, ep_ctl = _bound(ctx), _bound(ctx)
    proc = _spawn("_publisher", ep_pub, ep_ctl, args.footholds, args.vertices, args.seed,
                  600.0)
    best = 0.0
    try:
        sub = FootholdSubscriber(ep_pub, context=ctx)
        ctl = ctx.socket(zmq.REQ)
        ctl.setsockopt(zmq.LINGER, 0)
        ctl.connect(ep_ctl)
        for _ in range(1200):  # start-up and join: wait for warm-up sets
            if sub.receive(0.05) is not None:
                break
        else:
            raise RuntimeError("subscriber never received the publisher")
        sched = _SchedStat([os.getpid()])
        for trial, rate in enumerate(rates, start=1):
            n = max(200, int(rate * args.trial_s))
            while sub.receive(0.0) is not None:
                pass
            ctl.send_string(f"run {rate} {n} {trial}")
            if not ctl.poll(60_000):
                raise RuntimeError("publisher did not answer")
            ctl.recv_string()
            seqs: list[int] = []
            recv_ns: list[int] = []
            t0_ns = None
            load_1min = os.getloadavg()[0]
            cpu0, _ = sched.read()
            main0 = time.thread_time_ns()
            deadline = time.monotonic() + 30.0 + 2 * n / rate
            while time.monotonic() < deadline:
                fs = sub.receive(0.5)
                if fs is None or fs.map_stamp_ns != trial:
                    continue
                if fs.header.frame_id == "done":
                    t0_ns = fs.header.stamp_ns
                    break
                recv_ns.append(time.monotonic_ns())
                seqs.append(fs.header.seq)
            cpu1, _ = sched.read()
            main1 = time.thread_time_ns()
            ctl.send_string("stats")
            if not ctl.poll(60_000):
                raise RuntimeError("publisher did not answer")
            pub_span_s, pub_lag_ms = (float(x) for x in ctl.recv_string().split())
            lost = n - len(set(seqs))
            in_order = seqs == sorted(seqs)
            c = {**case, "rate_hz": rate}
            report.add_value(c, "footholds", "lost_messages", "1", lost)
            report.add_value(c, "machine", "load_avg_1min", "1", load_1min)
            # Did the publisher keep its schedule (sleep granularity, its own CPU share)?
            report.add_value(c, "publisher", "sent_rate_hz", "Hz", (n - 1) / max(pub_span_s, 1e-9))
            report.add_value(c, "publisher", "max_schedule_lag", "ms", pub_lag_ms)
            if seqs:  # CPU of the subscriber process per set received: all threads, Python's
                report.add_value(c, "footholds", "subscriber_cpu_per_set", "ms",
                                 (cpu1 - cpu0) * 1e-6 / len(seqs))
                report.add_value(c, "footholds", "subscriber_main_cpu_per_set", "ms",
                                 (main1 - main0) * 1e-6 / len(seqs))
            if len(seqs) > 1:
                span_s = (recv_ns[-1] - recv_ns[0]) * 1e-9
                report.add_value(c, "footholds", "received_rate_hz", "Hz",
                                 (len(seqs) - 1) / max(span_s, 1e-9))
            growth_ms = math.inf
            if t0_ns is not None and len(seqs) >= 8:
                delay_ms = [(r - t0_ns - s_ * 1e9 / rate) * 1e-6
                            for r, s_ in zip(recv_ns, seqs, strict=True)]
                report.add_stats(c, "footholds", "publish_to_decoded_delay", "ms", delay_ms)
                q = len(delay_ms) // 4
                growth_ms = float(np.median(delay_ms[-q:]) - np.median(delay_ms[:q]))
                report.add_value(c, "footholds", "delay_growth", "ms", growth_ms)
            # Sustained: nothing lost, in order, and the subscriber keeps up: its backlog
            # (the delay) grows by less than 5 % of the trial from the first to the last
            # quarter, i.e. it decodes at >= ~95 % of the publish rate. Loss-free alone is
            # not enough: socket buffers can hold hundreds of sets during a short trial.
            if lost == 0 and in_order and growth_ms <= _KEEP_UP_GROWTH * args.trial_s * 1e3:
                best = max(best, rate)
            else:
                break  # higher rates only fall further behind
        sched.close()
        ctl.send_string("quit")
        ctl.poll(5000)
        sub.close()
        ctl.close(0)
    finally:
        _stop(proc)
        ctx.destroy(linger=0)
    report.add_value(case, "footholds", "max_sustained_rate_hz", "Hz", best)


def run(args: argparse.Namespace) -> BenchReport:
    """Run every measurement; see the module docstring."""
    fs = make_foothold_set(args.footholds, args.vertices, args.seed)
    data = codec.encode(fs)
    blob = pickle.dumps(fs, protocol=pickle.HIGHEST_PROTOCOL)
    case = {"footholds": args.footholds, "vertices": args.vertices}
    report = BenchReport(NAME, params={
        "footholds": args.footholds, "vertices": args.vertices, "n": args.n,
        "rates_hz": args.rates, "trial_s": args.trial_s, "seed": args.seed,
        "codec_bytes": len(data), "pickle_bytes": len(blob),
        "protocol_version": codec.PROTOCOL_VERSION,
        "note": "shared 2-core machine: figures are noisy",
    })
    enc = time_calls(lambda: codec.encode(fs), args.n, warmup=20)
    dec = time_calls(lambda: codec.decode(data), args.n, warmup=20)
    p_enc = time_calls(lambda: pickle.dumps(fs, protocol=pickle.HIGHEST_PROTOCOL), args.n, 20)
    p_dec = time_calls(lambda: pickle.loads(blob), args.n, warmup=20)
    both = [a + b for a, b in zip(enc, dec, strict=True)]
    p_both = [a + b for a, b in zip(p_enc, p_dec, strict=True)]
    report.add_stats(case, "footholds", "encode", "ms", enc)
    report.add_stats(case, "footholds", "decode", "ms", dec)
    report.add_stats(case, "footholds", "encode+decode", "ms", both)
    report.add_stats(case, "pickle", "encode", "ms", p_enc)
    report.add_stats(case, "pickle", "decode", "ms", p_dec)
    report.add_stats(case, "pickle", "encode+decode", "ms", p_both)
    report.add_ratio(case, "pickle/footholds median encode+decode",
                     stats(p_both)["median"] / stats(both)["median"])
    report.params["load_avg_start"] = list(os.getloadavg())
    _round_trips(args, report, case)
    _sustained(args, report, case)
    report.params["load_avg_end"] = list(os.getloadavg())
    return report
