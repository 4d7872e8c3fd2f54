"""Database benchmark: sightings ingested from the bus, identification quality, REST latency under load.

    python -m bench.db_bench --out bench/results/db.json [--quick]

Real processes on loopback: a `dreus router`, `dreus db serve` (paper grid, SQLite in WAL with
synchronous=FULL on local disk) and `dreus db feed` senders (seeded survivors, every sighting through
a durable outbox, resent until acked). The bench polls the database's /metrics twice a second.

1. sustained: 60,000 sightings at 5,000/s from 5,000 people; the database must keep up (applied rate,
   queue depth, how long after the last send the last one was applied);
2. peak: 40,000 sightings as fast as the sender can put them: the most the database applies per second;
3. identification: the feed's ground truth (write_id -> person, never on the bus) against the
   survivors the database made: purity, fragmentation;
4. REST: ``GET /survivors`` (a mix of the default page, filters, sorts and deep pages) with wrk, paced
   to 200 requests/s (wrk's ``delay()`` per connection), on the database now holding 100,000
   sightings; again while 1,000 sightings/s are being ingested; unpaced, for capacity; and paced
   against a second, REST-only process on the same file with the list cache off (every request a
   query: what the cache buys);
5. consoles: a peak burst with no console connected, then the same burst with 50 rescue consoles on
   ``/events``, each reading what the console page reads (the changed survivors pushed in the events,
   every survivor as GeoJSON at first and on "full", the active alerts when told), at most every
   400 ms; alternately without and with them (0, 50, 0, 50, 0, 50, 0): how much they slow ingestion,
   each 50-console burst against the mean of the bursts beside it (the load on shared cores drifts).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import resource
import shutil
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from datetime import UTC, datetime
from pathlib import Path

import httpx
from rich.console import Console
from rich.table import Table

from bench.common import finish, machine
from services.launch import CLI, Service, start_router

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "bench-reader-token-0123456789"
ENV = {**os.environ, "DREUS_DB_TOKENS": f"bench:reader:{TOKEN}"}
TARGET_INGEST, TARGET_P99_MS, TARGET_RPS = 5000.0, 20.0, 200.0
QUERIES = ["/survivors", "/survivors?sort=-last_seen&limit=100", "/survivors?min_priority=0.4",
           "/survivors?emotion=fear&emotion=sad", "/survivors?bbox=0,0,64,64", "/survivors?offset=2000",
           "/survivors?status=located&since=5&sort=first_seen", "/survivors?limit=10&sort=id"]
log = Console(stderr=True, log_path=False)

WRK_LUA = """
local paths = {%(paths)s}
local i = 0
request = function()
  i = i %% #paths + 1
  return wrk.format("GET", paths[i], {["Authorization"] = "Bearer %(token)s"})
end
%(delay)s
done = function(summary, latency, requests)
  io.write(string.format('WRKJSON {"requests": %%d, "duration_us": %%d, "errors": %%d, "non2xx": %%d, '
    .. '"p50_us": %%d, "p90_us": %%d, "p99_us": %%d, "p999_us": %%d, "max_us": %%d, "mean_us": %%.1f}\\n',
    summary.requests, summary.duration, summary.errors.connect + summary.errors.read + summary.errors.write
    + summary.errors.timeout, summary.errors.status, latency:percentile(50), latency:percentile(90),
    latency:percentile(99), latency:percentile(99.9), latency.max, latency.mean))
end
"""


class Metrics(threading.Thread):
    """Polls /metrics: a time series of the counters the bench needs."""

    def __init__(self, url: str, every: float = 0.5) -> None:
        super().__init__(daemon=True)
        self.url, self.every, self.rows, self.stop = url, every, [], threading.Event()

    def read(self) -> dict[str, float]:
        text = httpx.get(f"{self.url}/metrics", timeout=5).text
        return {k: float(v) for k, v in (ln.rsplit(" ", 1) for ln in text.splitlines()
                                         if ln.startswith("dreus_db_") and "{" not in ln)}

    def run(self) -> None:
        t0 = time.monotonic()
        while not self.stop.wait(self.every):
            try:
                m = self.read()
            except httpx.HTTPError:
                continue
            self.rows.append({"t": round(time.monotonic() - t0, 3), "applied": m.get("dreus_db_applied_sighting", 0),
                              "queue": m.get("dreus_db_queue_depth", 0),
                              "duplicates": m.get("dreus_db_duplicates", 0),
                              "survivors": m.get("dreus_db_survivors", 0)})


class Consoles:
    """``n`` rescue consoles: each holds an ``/events`` stream and reads like the page does: every survivor
    (GeoJSON) at first and when an announcement says ``full`` (every 30 s, all consoles at once), the
    changed survivors from the announcement itself in between, and the active alerts when told. Responses
    and pushed changes are received, not parsed (a browser parses on its own CPU; here the consoles share
    the database's cores)."""

    ALERTS = "/alerts?state=open&state=acknowledged&limit=200&sort=-priority"

    def __init__(self, url: str, n: int) -> None:
        self.url, self.n = url, n
        self.clients = [httpx.Client(base_url=url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30)
                        for _ in range(n)]
        self.hello = threading.Semaphore(0)
        self.counts: Counter = Counter()
        self.threads = [threading.Thread(target=self._run, args=(c,), daemon=True) for c in self.clients]
        self.streams: list[httpx.Response] = []
        self.stopping = threading.Event()

    def _run(self, client: httpx.Client) -> None:
        last, kind, full, alerts = 0.0, "", False, False
        try:
            with client.stream("GET", "/events") as r:
                self.streams.append(r)
                for line in r.iter_lines():
                    if self.stopping.is_set():  # leave the stream: its connection closes with it
                        break
                    if line.startswith("event: "):
                        kind = line[7:]
                        self.counts[kind] += 1
                        if kind == "hello":  # logged in: the page reads every survivor and the alerts once
                            for path in ("/survivors?format=geojson", self.ALERTS):
                                self._get(client, path)
                            self.counts["full_reads"] += 1
                            self.hello.release()
                        continue
                    if not line.startswith("data: "):
                        continue
                    if kind == "survivors":
                        full = full or line.startswith('data: {"full":true')  # the page reads all on "full"
                        self.counts["pushed_bytes"] += len(line)
                    alerts = alerts or kind in ("alerts", "alert")
                    if (full or alerts) and time.monotonic() - last >= 0.4:  # the page coalesces over 400 ms
                        last = time.monotonic()
                        if full:
                            self._get(client, "/survivors?format=geojson")
                            self.counts["full_reads"] += 1
                        if alerts:
                            self._get(client, self.ALERTS)
                        full = alerts = False
        except (httpx.HTTPError, RuntimeError):  # closed by stop(), or the stream failed
            if not self.stopping.is_set():
                self.counts["stream_lost"] += 1

    def _get(self, client: httpx.Client, path: str) -> None:
        """A read, counted ok or bad (a refused connection too: the console carries on, as a page would)."""
        try:
            ok = client.get(path).status_code == 200
        except httpx.HTTPError:
            ok = False
        self.counts["refetch_ok" if ok else "refetch_bad"] += 1

    def start(self, timeout_s: float = 120.0) -> None:
        """Open the consoles one after another (people log in over a few seconds, not in one instant)
        and wait until each has its stream open and has read what the page reads at login."""
        for t in self.threads:
            t.start()
            time.sleep(0.05)
        deadline = time.monotonic() + timeout_s
        for _ in range(self.n):  # every console has its stream open and its first reads done before the burst
            if not self.hello.acquire(timeout=max(deadline - time.monotonic(), 0.01)):
                raise RuntimeError(f"only {self.counts['hello']} of {self.n} consoles connected")

    def stop(self) -> dict:
        """Close every stream (a connection left open would count against the database's 64 per client)."""
        self.stopping.set()
        for r in list(self.streams):
            r.close()
        for t in self.threads:
            t.join(20)
        for c in self.clients:
            c.close()
        return dict(self.counts)


def feed(router: str, tmp: Path, ident: str, count: int, rate: float, survivors: int, t0: float) -> dict:
    argv = [*CLI, "db", "feed", "--router", router, "--mission", "bench", "--id", ident, "--count", str(count),
            "--rate", str(rate), "--survivors", str(survivors), "--scenario", "paper", "--chunk", "500",
            "--seed", "0", "--t0", str(t0), "--outbox", str(tmp / f"outbox-{ident}.sqlite"),
            "--truth", str(tmp / f"truth-{ident}.csv"), "--wait-acks", "120", "--retry", "5"]
    out = subprocess.run(argv, capture_output=True, text=True, timeout=900)
    if out.returncode != 0:
        raise RuntimeError(f"feed {ident} failed: {out.stderr[-1500:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def window(rows: list[dict], t0: float, t1: float) -> dict:
    """Applied rate and worst queue depth between two bench times (from the polled series)."""
    inside = [r for r in rows if t0 <= r["t"] <= t1]
    if len(inside) < 2:
        return {"applied_per_s": None, "max_queue": None}
    base = inside[0]["applied"]
    grow = [i for i, r in enumerate(inside) if r["applied"] > base]
    if not grow:
        return {"applied_per_s": None, "max_queue": max(r["queue"] for r in inside)}
    first, last = inside[max(grow[0] - 1, 0)], inside[grow[-1]]  # from the last sample before the first write
    span = last["t"] - first["t"]
    return {"applied_per_s": round((last["applied"] - first["applied"]) / span, 1) if span > 0 else None,
            "max_queue": max(r["queue"] for r in inside), "last_applied_at_s": round(last["t"] - t0, 2)}


def phase(name: str, metrics: Metrics, t_origin: float, fn) -> dict:
    t0 = time.monotonic() - t_origin
    result = fn()
    time.sleep(1.5)  # let the poller see the tail
    t1 = time.monotonic() - t_origin
    result.update(window(metrics.rows, t0, t1), start_s=round(t0, 2), end_s=round(t1, 2))
    log.log(f"{name}: {result}")
    return result


def truth(tmp: Path, ident: str = "*") -> dict[str, int]:
    """write_id -> person, from the feeds' ground-truth files (one per sender)."""
    out: dict[str, int] = {}
    for path in sorted(tmp.glob(f"truth-{ident}.csv")):
        with open(path) as f:
            out.update((w, int(p)) for w, p in csv.reader(f))
    return out


def applied_rate(db: Path, ids: set[str]) -> dict:
    """How fast the database applied one sender's sightings, from its own commit timestamps."""
    with sqlite3.connect(db) as conn:
        stamps = sorted(datetime.fromisoformat(r[1]).timestamp() for r in conn.execute(
            "SELECT write_id, received_at FROM sightings") if r[0] in ids)
    span = stamps[-1] - stamps[0] if len(stamps) > 1 else 0.0
    return {"applied": len(stamps), "applied_span_s": round(span, 3),
            "applied_per_s": round((len(stamps) - 1) / span, 1) if span > 0 else None}


def identification(tmp: Path, db: Path) -> dict:
    """Purity and fragmentation of the database's survivors against the feed's ground truth."""
    truth_of = truth(tmp)
    with sqlite3.connect(db) as conn:
        rows = conn.execute("SELECT write_id, survivor_id, matched_by FROM sightings").fetchall()
    by_survivor: dict[int, Counter] = defaultdict(Counter)
    by_person: dict[int, Counter] = defaultdict(Counter)
    for w, sid, _ in rows:
        by_survivor[sid][truth_of[w]] += 1
        by_person[truth_of[w]][sid] += 1
    n = len(rows)
    owner = {sid: c.most_common(1)[0][0] for sid, c in by_survivor.items()}  # a survivor's majority person
    right: Counter = Counter()
    for w, sid, how in rows:
        right[how] += truth_of[w] == owner[sid]
    by_how = Counter(r[2] for r in rows)
    return {"sightings": n, "purity_by_match": {h: round(right[h] / k, 4) for h, k in by_how.items()},
            "people_seen": len(by_person), "survivors_made": len(by_survivor),
            "survivors_per_person": round(len(by_survivor) / max(len(by_person), 1), 4),
            "purity": round(sum(c.most_common(1)[0][1] for c in by_survivor.values()) / n, 4),
            "completeness": round(sum(c.most_common(1)[0][1] for c in by_person.values()) / n, 4),
            "matched_by": dict(Counter(r[2] for r in rows))}


def wrk(url: str, tmp: Path, seconds: int, connections: int, rate: float | None, think_ms: float = 1.0) -> dict:
    """One wrk run; with ``rate``, each connection waits ``connections / rate - think_ms`` between requests
    (wrk's ``delay()``), so the whole run offers about ``rate`` requests/s (see :func:`paced`)."""
    if shutil.which("wrk") is None:
        return {"skipped": "wrk is not installed (apt-get install wrk)"}
    wait = 0.0 if rate is None else max(connections * 1000.0 / rate - think_ms, 0.0)
    delay = "" if rate is None else f"delay = function() return {wait:.2f} end"
    script = tmp / f"wrk-{connections}-{rate}-{think_ms:.1f}.lua"
    script.write_text(WRK_LUA % {"paths": ", ".join(f'"{q}"' for q in QUERIES), "token": TOKEN, "delay": delay})
    out = subprocess.run(["wrk", "-t", "1", "-c", str(connections), "-d", f"{seconds}s", "--timeout", "5s",
                          "-s", str(script), url], capture_output=True, text=True, timeout=seconds + 60)
    line = next((ln for ln in out.stdout.splitlines() if ln.startswith("WRKJSON ")), None)
    if line is None:
        raise RuntimeError(f"wrk gave no summary: {out.stdout[-1500:]} {out.stderr[-500:]}")
    r = json.loads(line[len("WRKJSON "):])
    ms = {f"{k[:-3]}_ms": round(r[k] / 1000, 2) for k in ("p50_us", "p90_us", "p99_us", "p999_us", "max_us")}
    return {"requests": r["requests"], "rps": round(r["requests"] / (r["duration_us"] / 1e6), 1),
            "errors": r["errors"], "non2xx": r["non2xx"], "connections": connections,
            "paced_rps": rate, "seconds": seconds, **ms, "mean_ms": round(r["mean_us"] / 1000, 2)}


def paced(url: str, tmp: Path, seconds: int, rate: float, connections: int = 8) -> dict:
    """About ``rate`` requests/s: a short calibration run measures the mean latency, then each
    connection's wait between requests is ``connections / rate`` minus that latency."""
    probe = wrk(url, tmp, 3, connections, rate)
    if "skipped" in probe:
        return probe
    return {**wrk(url, tmp, seconds, connections, rate, think_ms=probe["mean_ms"]), "calibration": probe}


def plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.2))
    series = report["series"]
    a.plot([r["t"] for r in series], [r["applied"] for r in series], color="C0", label="sightings applied")
    phases = (("sustained", report["ingest"].get("sustained"), "C1"), ("peak", report["ingest"].get("peak"), "C2"),
              ("1000/s during REST", report["rest"].get("paced_200_while_ingesting_1000", {}).get("ingest"), "C3"))
    for name, ph, color in phases:
        if ph and "start_s" in ph:
            a.axvspan(ph["start_s"], ph["end_s"], color=color, alpha=0.15, label=name)
    a.set_xlabel("time (s)")
    a.set_ylabel("sightings applied (cumulative)")
    a.set_title(f"ingest: sustained {report['ingest']['sustained'].get('applied_per_s')}/s, "
                f"peak {report['ingest']['peak'].get('applied_per_s')}/s")
    a.legend(loc="upper left", fontsize=8)
    runs = {k: v for k, v in report["rest"].items() if isinstance(v, dict) and "p99_ms" in v}
    labels, x = list(runs), range(len(runs))
    for i, q in enumerate(("p50_ms", "p90_ms", "p99_ms")):
        b.bar([j + (i - 1) * 0.25 for j in x], [runs[k][q] for k in labels], width=0.25, label=q[:-3])
    b.axhline(TARGET_P99_MS, color="red", ls="--", lw=1, label=f"target p99 {TARGET_P99_MS:g} ms")
    short = {"paced_200": "paced 200/s", "paced_200_while_ingesting_1000": "paced 200/s\n+ ingest 1000/s",
             "unpaced_capacity": "unpaced", "paced_200_no_cache": "paced 200/s\nno cache"}
    b.set_xticks(list(x), [f"{short.get(k, k)}\n{runs[k]['rps']:.0f} req/s" for k in labels], fontsize=8)
    b.set_ylabel("GET /survivors latency (ms)")
    b.set_yscale("log")
    b.set_title(f"REST (wrk), {report['config']['survivors_in_db']} survivors, "
                f"{report['config']['sightings_in_db']:,} sightings")
    b.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def summary(report: dict) -> Table:
    t = Table(title="database benchmark")
    t.add_column("what")
    t.add_column("value", justify="right")
    ing = report["ingest"]
    t.add_row("sustained: sent / applied per s", f"{ing['sustained']['rate']} / {ing['sustained']['applied_per_s']}")
    t.add_row("sustained: last applied after the last send", f"{ing['sustained']['ack_lag_s']} s")
    t.add_row("peak: applied per s", f"{ing['peak']['applied_per_s']}")
    t.add_row("bursts with 0 / 50 consoles: applied per s (medians)",
              f"{ing['consoles_0_median_per_s']} / {ing['consoles_50_median_per_s']}"
              f" ({ing['consoles_slowdown_pct']} % slower, the median of {ing['consoles_slowdown_paired_pct']}"
              " against the bursts beside each)")
    idn = report["identification"]
    t.add_row("identification: purity / survivors per person", f"{idn['purity']} / {idn['survivors_per_person']}")
    for k, v in report["rest"].items():
        if isinstance(v, dict) and "p99_ms" in v:
            t.add_row(f"REST {k}: req/s, p50 / p99 ms", f"{v['rps']}, {v['p50_ms']} / {v['p99_ms']}")
    for k, ok in report["targets"].items():
        t.add_row(k, "-" if ok is None else ("met" if ok else "NOT met"))
    return t


def cpu_s(pid: int) -> float:
    """CPU seconds (user + system) process ``pid`` has used so far, from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def consoles_effect(bursts: list[dict]) -> dict:
    """The 50-console slowdown from alternating bursts (0, 50, 0, 50, ..., 0 consoles): each 50-console
    burst against the mean of the bursts without on either side (the load on these shared cores drifts
    within minutes), the median of those; and the medians of each kind."""
    rate = [b["applied_per_s"] if "failed" not in b else None for b in bursts]
    paired = []
    for j in range(1, len(bursts) - 1, 2):
        lo, hi, mid = rate[j - 1], rate[j + 1], rate[j]
        paired.append(None if None in (lo, hi, mid) else round(100 * (1 - mid / ((lo + hi) / 2)), 1))
    cpu = [b.get("db_cpu_s") for b in bursts]
    cpu_paired = [None if None in (cpu[j - 1], cpu[j + 1], cpu[j]) else
                  round(100 * (cpu[j] / ((cpu[j - 1] + cpu[j + 1]) / 2) - 1), 1) for j in range(1, len(bursts) - 1, 2)]
    zero = [r for r, b in zip(rate, bursts, strict=True) if b["consoles"] == 0 and r]
    fifty = [r for r, b in zip(rate, bursts, strict=True) if b["consoles"] == 50 and r]
    return {"consoles_0_median_per_s": round(statistics.median(zero), 1) if zero else None,
            "consoles_50_median_per_s": round(statistics.median(fifty), 1) if fifty else None,
            "consoles_slowdown_paired_pct": paired,
            "consoles_db_cpu_extra_paired_pct": cpu_paired,  # the database's CPU for the same burst, 50 vs 0
            "consoles_db_cpu_extra_pct": None if not cpu_paired or None in cpu_paired
            else statistics.median(cpu_paired),
            "consoles_slowdown_pct": None if not paired or None in paired else statistics.median(paired)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "db.json")
    p.add_argument("--quick", action="store_true", help="small counts (smoke test)")
    a = p.parse_args(argv)
    t_start = time.perf_counter()
    sustained, peak, people = (3000, 1000, 200) if a.quick else (60_000, 40_000, 5000)
    rate, rest_s = (1000.0, 2) if a.quick else (TARGET_INGEST, 20)
    report: dict = {"date": datetime.now(UTC).isoformat(timespec="seconds"),
                    "machine": {**machine(), "loadavg_1m": os.getloadavg()[0]}, "quick": a.quick,
                    "config": {"scenario": "paper (128 x 128)", "people": people, "sustained_count": sustained,
                               "sustained_rate": rate, "peak_count": peak, "queries": QUERIES,
                               "storage": "SQLite WAL, synchronous=FULL, local disk; batches of up to 2000",
                               "transport": "tcp loopback via one dreus router"}, "ingest": {}, "rest": {}}
    with tempfile.TemporaryDirectory(prefix="db-bench-") as tmpdir:
        tmp = Path(tmpdir)
        router, endpoint = start_router(tmp)
        db = Service("db", [*CLI, "db", "serve", "--router", endpoint, "--mission", "bench", "--scenario", "paper",
                            "--db", f"sqlite:///{tmp / 'db.sqlite'}", "--port", "0",
                            # the 50 consoles all come from 127.0.0.1, with a stream and a read each: two
                            # connections a console, past the 64 a client may hold (which shed some of them)
                            "--max-per-client", "256"], False, log=tmp / "db.log",
                     env=ENV)
        db.start(stdout=subprocess.PIPE)
        try:
            url = json.loads(db.proc.stdout.readline())["http"]
            metrics = Metrics(url)
            metrics.start()
            t0 = time.monotonic()
            world_t = 0.0  # the feeds continue one world clock: the same people, seen later
            for name, count, r, ident in (("sustained", sustained, rate, "0"), ("peak", peak, 0.0, "1")):
                ph = phase(name, metrics, t0, lambda c=count, r=r, i=ident, w=world_t: feed(
                    endpoint, tmp, i, c, r, people, w))
                world_t += count / (r or 1000.0)
                ph["ack_lag_s"] = round(ph["total_s"] - ph["send_s"], 3)
                ph["polled_per_s"] = ph.pop("applied_per_s")  # coarse (0.5 s polls); the exact rate from the db:
                ph.update(applied_rate(tmp / "db.sqlite", set(truth(tmp, ident))))
                report["ingest"][name] = ph
            m = metrics.read()
            report["config"].update(survivors_in_db=int(m["dreus_db_survivors"]),
                                    sightings_in_db=int(m["dreus_db_applied_sighting"]))
            report["identification"] = identification(tmp, tmp / "db.sqlite")
            log.log(f"identification: {report['identification']}")
            report["rest"]["paced_200"] = paced(url, tmp, rest_s, TARGET_RPS)
            background: dict = {}
            bg = threading.Thread(target=lambda: background.update(phase(
                "ingest during REST", metrics, t0, lambda: feed(endpoint, tmp, "2", int(1000 * (rest_s + 6)), 1000.0,
                                                                people, world_t))))
            bg.start()
            time.sleep(1.0)
            report["rest"]["paced_200_while_ingesting_1000"] = paced(url, tmp, rest_s, TARGET_RPS)
            bg.join()
            report["rest"]["paced_200_while_ingesting_1000"]["ingest"] = background
            report["rest"]["unpaced_capacity"] = wrk(url, tmp, max(rest_s // 2, 2), 8, None)
            raw = Service("db-raw", [*CLI, "db", "serve", "--no-bus", "--mission", "bench", "--scenario", "paper",
                                     "--db", f"sqlite:///{tmp / 'db.sqlite'}", "--port", "0", "--cache-ms", "0"],
                          False, log=tmp / "db-raw.log", env=ENV)
            raw.start(stdout=subprocess.PIPE)
            try:  # a second, REST-only process on the same file, with the list cache off: every request queried
                raw_url = json.loads(raw.proc.stdout.readline())["http"]
                report["rest"]["paced_200_no_cache"] = paced(raw_url, tmp, rest_s, TARGET_RPS)
            finally:
                raw.stop()
            for k, v in report["rest"].items():
                log.log(f"REST {k}: {v}")
            burst = 1000 if a.quick else 20_000  # the same burst, alternately without and with 50 consoles
            rounds = 1 if a.quick else 3
            plan = [*(n for _ in range(rounds) for n in (0, 50)), 0]  # 0, 50, 0, 50, ..., 0
            bursts = []
            for j, n in enumerate(plan):
                name, ident = f"console_burst_{j}", str(3 + j)
                consoles = Consoles(url, n)
                consoles.start()
                cpu0 = (cpu_s(db.proc.pid), resource.getrusage(resource.RUSAGE_SELF))
                try:
                    ph = phase(name, metrics, t0, lambda i=ident, w=world_t: feed(endpoint, tmp, i, burst, 0.0,
                                                                               people, w))
                    me = resource.getrusage(resource.RUSAGE_SELF)
                    ph.update(db_cpu_s=round(cpu_s(db.proc.pid) - cpu0[0], 2),  # the database's own work
                              consoles_cpu_s=round(me.ru_utime + me.ru_stime - cpu0[1].ru_utime - cpu0[1].ru_stime, 2))
                except RuntimeError as exc:  # the feed gave up waiting for its acks: the consoles swamped the db
                    ph = {"failed": str(exc)[-300:], "applied_per_s": None}
                    log.log(f"{name}: {ph}")
                finally:
                    seen = consoles.stop()
                ph["console_events"] = seen
                world_t += burst / 1000.0
                ph["polled_per_s"] = ph.pop("applied_per_s")
                ph.update(applied_rate(tmp / "db.sqlite", set(truth(tmp, ident))), consoles=n)
                bursts.append(ph)
            ing = report["ingest"]
            ing["console_bursts"] = bursts
            ing["peak_0_consoles"], ing["peak_50_consoles"], ing["peak_0_consoles_after"] = bursts[:3]
            ing.update(consoles_effect(bursts))
            metrics.stop.set()
            report["series"] = metrics.rows
        finally:
            db.stop()
            router.stop()
    sus, rest = report["ingest"]["sustained"], report["rest"]["paced_200"]
    report["targets"] = {
        f"ingest >= {TARGET_INGEST:g} sightings/s sustained": None if a.quick else bool(
            sus["rate"] >= 0.98 * TARGET_INGEST and (sus["applied_per_s"] or 0) >= 0.98 * TARGET_INGEST
            and sus["ack_lag_s"] < 2.0),
        f"GET /survivors p99 < {TARGET_P99_MS:g} ms at {TARGET_RPS:g} req/s": None if a.quick or "p99_ms" not in rest
        else bool(rest["p99_ms"] < TARGET_P99_MS and rest["rps"] >= 0.95 * TARGET_RPS and not rest["non2xx"]),
        "50 consoles slow ingestion by at most 10 %": None if a.quick else (
            False if "failed" in report["ingest"]["peak_50_consoles"] or report["ingest"]["consoles_slowdown_pct"]
            is None else bool(report["ingest"]["consoles_slowdown_pct"] <= 10.0))}
    report["targets_note"] = "from the issue; not judged with --quick"
    report["machine"]["loadavg_1m_end"] = os.getloadavg()[0]
    return finish(report, a.out, "db.png", plot, summary, t_start)


if __name__ == "__main__":
    sys.exit(main())
