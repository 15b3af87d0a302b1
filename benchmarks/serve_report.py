"""The ``serve`` section of ``docs/benchmarks.md`` and the console summary, rendered from the figures.

Every table is built as data (label, figures) and rendered by :func:`benchmarks.common.md_table`
(markdown) or :func:`benchmarks.common.print_table` (console).
"""

from __future__ import annotations

from typing import Any

from benchmarks.common import md_table, met, print_table
from benchmarks.peers import GRPC_WORKERS
from benchmarks.serve_load import (
    CONDITIONS,
    FIFO_PRIORITY,
    LEVER_ROWS,
    LOAD_TARGETS,
    NICE,
    PEER_ROWS,
    SWITCH_INTERVAL_S,
    ZENOH_RUNTIME,
)
from benchmarks.serve_wire import CLIENT_POLL_ROWS, MTLS_ROW, WIRE_ROWS
from policylib.serve.hostqos import CONTROLLER_SPIN_US
from policylib.spec import OBS_DIM

#: Targets of the serving path (the verdicts are computed in :mod:`benchmarks.serve`).
TARGETS = {
    "act_zenoh_vs_echo_p50": 1.15,
    "act_zenoh_p99_ms": 1.0,
    "act_mtls_vs_act_p50": 1.10,
    "act_inproc_p50_us": 30.0,
    "select_cached_p99_ms": 1.0,
    "select_cold_p99_ms": 5.0,
    "speedup_vs_sb3": 30.0,
    "mem_ratio": 1.2,
}
_NAN = float("nan")
_LAT_HEADER = ("path", "p50 (µs)", "p99 (µs)")

EXPLANATION = (
    "The act over Zenoh adds the server's decode + `Runtime.act` + encode to the floor; the server-time rows "
    "show what each server spends per request. A server thread that sleeps between requests pays twice: the "
    "wake-up, and an act on cold caches (a halted vCPU loses its cache contents; the idle-gap in-process row "
    "shows it without Zenoh). So `policylib serve` busy-polls its act channel for up to `--poll-us` after an "
    "act that came within that window of the previous one (`QueryPoller`): with back-to-back requests, as "
    "in this benchmark, its act thread never sleeps, and the shipped act can come close to, or beat, the raw "
    "echo, which sleeps. The polling echo is the like-for-like floor for that design, and the `--poll-us 0` row "
    "the like-for-like act for the raw echo. Polling is not free where CPUs are scarce: pinned to one CPU the "
    "spinning thread competes with its own Zenoh threads, and with the CPU latency request idle CPUs poll "
    "already; both measured slower with polling, so there `serve` does not poll by default "
    "(`hostqos.auto_poll_us`; the tables show the window each server used). The CPU latency request removes "
    "the wake-up cost for every process alike, so the floor falls several-fold and the act's fixed Python "
    "work (decode, `Runtime.act`, encode, client decode) weighs more against it. "
    "The mTLS row adds TLS encryption of every message on both ends and the server's access-control check of "
    "each query and reply to the act row. "
    "Select times are measured by the server (`select_ms` in the reply: everything up to the reference swap). "
    "The memory per SB3 policy counts the whole torch module (actor and critic), which is what loading a "
    "policy per task holds."
)


def _us(d: dict[str, Any] | None) -> list[str]:
    d = d or {}
    return [f"{d.get('p50', _NAN):.1f}", f"{d.get('p99', _NAN):.1f}"]


def _ms(d: dict[str, Any]) -> list[str]:
    return [f"{d['p50']:.3f}", f"{d['p99']:.3f}", str(d["n"])]


def _window(w: dict[str, Any], row: str) -> str:
    us = w.get(f"{row}_poll_us")
    return "window unknown" if us is None else f"{us:g} µs window" if us else "none"


def _wire_labels(w: dict[str, Any]) -> dict[str, str]:
    spin = f"up to {CONTROLLER_SPIN_US:g} µs"
    return {
        "echo": "raw zenoh-python query/reply echo, same payload sizes (**the floor**)",
        "echo_poll": "... the same echo busy-polling as `serve` does with its default window "
        f"(`QueryPoller`, polling: {_window(w, 'echo_poll')})",
        "act": "**act over Zenoh**, `policylib serve` as shipped (PolicyClient.act -> server subprocess -> reply; "
        f"default polling: {_window(w, 'act')})",
        "act_block": "... act over Zenoh with `--poll-us 0` (the act thread always sleeps in `recv()`)",
        MTLS_ROW: "act over mutual TLS with access control (`policylib serve --zenoh-config`, the server config of "
        "`policylib secure init`: TLS listener, client certificates, ACL by role; the client a Zenoh client with "
        f"the controller's certificate; otherwise as the act row; polling: {_window(w, MTLS_ROW)})",
        "echo_cpoll": f"raw echo (the floor's server), the client polling for each reply ({spin})",
        "act_cpoll": f"act, `serve` as shipped, the client polling for each reply (`PolicyClient(spin_us=...)`, "
        f"{spin}, as `examples/robot_controller.py` does; same server as the act row, whose "
        "server time includes these requests)",
    }


def wire_rows(w: dict[str, Any]) -> list[list[str]]:
    """The rows of one wire variant: each :data:`WIRE_ROWS` row and its server's own time, then the polling clients."""
    labels = _wire_labels(w)
    rows = []
    for row in (*(r for r, _, _ in WIRE_ROWS), MTLS_ROW):
        if row not in w:
            continue
        srv = w.get(f"server_{row}_us") or {}
        rows.append([labels[row], *_us(w[row])])
        own = f"... its server's own time per request (receipt -> reply sent, last {srv.get('n', 0):.0f})"
        rows.append([own, *_us(srv)])
    rows += [[labels[row], *_us(w[row])] for row, _ in CLIENT_POLL_ROWS]
    return rows


def _inproc_rows(r: dict[str, Any]) -> list[list[str]]:
    ip, cc = r["inproc"], r.get("check_cost") or {}
    check = [
        [
            "in-process `Runtime.act` as shipped (merged; interleaved with the next row in blocks, both robots of "
            "one fleet acting with the same folded actor)",
            *_us(cc.get("checked")),
        ],
        [
            "... the same act without the finite-action check (the action's NaN/Inf dot-product test)",
            *_us(cc.get("unchecked")),
        ],
    ]
    return [
        [
            "in-process `Runtime.act` (LoRA merged, the server default; interleaved with the next row in "
            "blocks of 1000)",
            *_us(ip["merged"]),
        ],
        ["in-process `Runtime.act` (LoRA unmerged, `--no-merge`)", *_us(ip["unmerged"])],
        [
            f"in-process `Runtime.act`, {r['gap_us']:.0f} µs idle before each call (caches cold, as in a sleeping "
            "server; run after the hot rows)",
            *_us(ip["gaps"]),
        ],
        *(check if cc else []),
        ["SB3 `policy.predict(obs, deterministic=True)` (torch, 1 thread)", *_us(r["sb3_predict"])],
    ]


def _variant_lines(r: dict[str, Any], key: str, head: str) -> list[str]:
    q = r.get(key) or {}
    if not q:
        return []
    if "unavailable" in q:
        return [head, "", f"not measured: {q['unavailable']}", ""]
    sel = q["select_cached"]
    cached = ["select, cached adapter (server-side swap; µs)", f"{sel['p50'] * 1e3:.1f}", f"{sel['p99'] * 1e3:.1f}"]
    return [head, "", *md_table(_LAT_HEADER, [*wire_rows(q), cached]), ""]


def _switch_rows(r: dict[str, Any]) -> list[list[str]]:
    w = r["wire"]
    return [
        ["select, cached adapter (server-side swap)", *_ms(w["select_cached"])],
        ["select, cached adapter (client round trip, incl. state file write)", *_ms(w["select_cached_rtt"])],
        ["select, cold from the store (server-side: read + sha256 + validate + prepare)", *_ms(r["select_cold"])],
        ["SB3 way: `PPO.load` (full policy) + `VecNormalize.load`", *_ms(r["sb3_switch"])],
    ]


def _memory_rows(mem: dict[str, Any]) -> list[list[str]]:
    sb3 = {m["count"]: m for m in mem["sb3"]}
    measured = [m["count"] for m in mem["sb3"] if not m.get("extrapolated")]
    rows = []
    for a in mem["adapters"]:
        c, s = a["count"], sb3.get(a["count"])
        d = (a["rss_after"] - a["rss_before"]) / 1e6
        sd = (s["rss_after"] - s["rss_before"]) / 1e6 if s else _NAN
        if not c:
            sb3_rss = f"{s['rss_after'] / 1e6:.0f}" if s else "?"
            rows.append(
                [
                    "0",
                    f"0 (process RSS {a['rss_after'] / 1e6:.0f} MB incl. the frozen base)",
                    "-",
                    "-",
                    "-",
                    f"0 (process RSS {sb3_rss} MB)",
                    "-",
                ]
            )
            continue
        ex = f" (extrapolated from {measured[-1]})" if s and s.get("extrapolated") else ""
        per, tens = d * 1e3 / c, a["tensor_bytes"] / c / 1e3
        rows.append(
            [
                str(c),
                f"{d:.2f}",
                f"{per:.1f}",
                f"{tens:.1f}",
                f"{per / tens:.2f}",
                f"{sd:.1f}{ex}",
                f"{sd * 1e3 / c:.0f}",
            ]
        )
    return rows


def _target_line(t: dict[str, Any], w: dict[str, Any], prefix: str, label: str) -> str:
    p = f"{prefix}_" if prefix else ""
    return (
        f"- {label}act over Zenoh p50 <= {TARGETS['act_zenoh_vs_echo_p50']:g}x the raw echo p50: "
        f"{t[p + 'act_vs_echo']:.2f}x -- {met(t[p + 'act_vs_echo_ok'])}; p99 <= {TARGETS['act_zenoh_p99_ms']:g} ms: "
        f"{w['act']['p99'] / 1e3:.3f} ms -- {met(t[p + 'act_p99_ok'])}. Like for like: "
        f"{t[p + 'act_vs_echo_poll']:.2f}x the polling echo; with `--poll-us 0`, {t[p + 'block_vs_echo']:.2f}x the "
        f"raw echo (p99 {w['act_block']['p99'] / 1e3:.3f} ms). With the client polling for its reply (as the robot "
        f"controller example): {t[p + 'cpoll_vs_echo']:.2f}x the raw echo, {t[p + 'cpoll_vs_echo_cpoll']:.2f}x the "
        f"raw echo with a polling client, p99 {w['act_cpoll']['p99'] / 1e3:.3f} ms"
    )


def _mtls_line(t: dict[str, Any], w: dict[str, Any], prefix: str, label: str) -> list[str]:
    p = f"{prefix}_" if prefix else ""
    if p + "mtls_vs_act" not in t:
        return []
    return [
        f"- {label}act over mTLS with ACLs p50 <= {TARGETS['act_mtls_vs_act_p50']:g}x the act p50: "
        f"{t[p + 'mtls_vs_act']:.2f}x ({w[MTLS_ROW]['p50']:.1f} vs {w['act']['p50']:.1f} µs) -- "
        f"{met(t[p + 'mtls_vs_act_ok'])}; p99 {w[MTLS_ROW]['p99'] / 1e3:.3f} ms"
    ]


def _check_cost_line(r: dict[str, Any]) -> list[str]:
    cc, t = r.get("check_cost"), r["targets"]
    if not cc or "check_cost_within_noise_ok" not in t:
        return []
    diffs = cc["block_diff_us"]
    return [
        f"- the finite-action check's cost within the noise: {cc['diff_us']:.2f} µs at p50 ({cc['fraction']:.1%} of "
        f"the in-process act) against a spread of {cc['noise_us']:.2f} µs of the shipped act's p50 over its "
        f"{len(diffs)} blocks -- {met(t['check_cost_within_noise_ok'])}; per block pair {min(diffs):.2f} to "
        f"{max(diffs):.2f} µs"
    ]


def _target_lines(r: dict[str, Any]) -> list[str]:
    t, w, ip, mem = r["targets"], r["wire"], r["inproc"], r["memory"]
    lines = [_target_line(t, w, "", ""), *_mtls_line(t, w, "", "")]
    if "qos_act_vs_echo" in t:
        label = "with the CPU latency request of 0 µs: "
        lines += [_target_line(t, r["wire_qos"], "qos", label), *_mtls_line(t, r["wire_qos"], "qos", label)]
    if "pinned_act_vs_echo" in t:
        label = "pinned (`serve --cpus`): "
        lines += [_target_line(t, r["wire_pinned"], "pinned", label), *_mtls_line(t, r["wire_pinned"], "pinned", label)]
    speedup = TARGETS["speedup_vs_sb3"]
    return [
        *lines,
        f"- in-process act p50 <= {TARGETS['act_inproc_p50_us']:g} µs: {ip['merged']['p50']:.1f} µs (merged, the "
        f"default) -- {met(t['inproc_ok'])} ({ip['unmerged']['p50']:.1f} µs unmerged)",
        *_check_cost_line(r),
        f"- cached select p99 <= {TARGETS['select_cached_p99_ms']:g} ms (server-side): "
        f"{w['select_cached']['p99']:.3f} ms -- {met(t['cached_ok'])}; {t['cached_speedup']:.0f}x faster than the "
        f"SB3 way at p50 (target {speedup:g}x) -- {met(t['cached_speedup_ok'])}",
        f"- cold select p99 <= {TARGETS['select_cold_p99_ms']:g} ms (server-side): {r['select_cold']['p99']:.3f} ms "
        f"-- {met(t['cold_ok'])}; {t['cold_speedup']:.0f}x faster than the SB3 way at p50 -- "
        f"{met(t['cold_speedup_ok'])}",
        f"- memory per cached adapter <= {TARGETS['mem_ratio']:g}x its tensor bytes: {t['mem_ratio']:.2f}x at "
        f"{max(m['count'] for m in mem['adapters'])} adapters -- {met(t['mem_ok'])}",
    ]


def _stalls_lines(r: dict[str, Any]) -> list[str]:
    if not r.get("stalls"):
        return []
    per_cpu = "; ".join(
        f"CPU {c}: {v['per_s']:.0f}/s, {v['lost']:.1%} of the time, longest {v['max_ms']:.2f} ms"
        for c, v in r["stalls"].items()
    )
    return [
        "CPU stalls during a 2 s busy loop on each CPU (gaps over 200 µs: time the host or kernel took the CPU "
        f"away; they put a floor under every p99 below): {per_cpu}.",
        "",
    ]


def markdown(r: dict[str, Any]) -> str:
    """The markdown of the ``serve`` section from the figures of :func:`benchmarks.serve.run_serve_bench`."""
    w = r["wire"]
    pin = (r.get("wire_pinned") or {}).get("pin", ["?", "?"])
    lines = [
        f"Run {r['date']} on {r['machine']}. {r['note']}",
        "",
        *_stalls_lines(r),
        f"Act latency, {r['n']} requests per row (the Zenoh rows interleaved in blocks of 1000, in rotating order, "
        f"so they see the same load); payloads: request {w['request_bytes']} B ({OBS_DIM} x f32 bin), reply "
        f"{w['reply_bytes']} B.",
        "",
        *md_table(_LAT_HEADER, [*wire_rows(w), *_inproc_rows(r)]),
        "",
        *_variant_lines(
            r,
            "wire_qos",
            "With a CPU latency request of 0 µs held during the rows (`policylib serve --cpu-latency-us 0`: idle "
            "CPUs poll instead of sleeping; the benchmark holds it for all processes):",
        ),
        *_variant_lines(
            r,
            "wire_pinned",
            f"With every server pinned to CPU {pin[0]} and this client to CPU {pin[1]} (`policylib serve --cpus N`; "
            "no CPU latency request):",
        ),
        *md_table(("switch", "p50 (ms)", "p99 (ms)", "n"), _switch_rows(r)),
        "",
        "Resident memory (psutil RSS delta after loading, fresh subprocess per row):",
        "",
        *md_table(
            (
                "count",
                "cached adapters: RSS delta (MB)",
                "per adapter (kB)",
                "tensor kB",
                "ratio",
                "full SB3 policies: RSS delta (MB)",
                "per policy (kB)",
            ),
            _memory_rows(r["memory"]),
            "rrrrrrr",
        ),
        "",
        "Targets:",
        "",
        *_target_lines(r),
        "",
        EXPLANATION,
    ]
    return "\n".join(lines)


def print_summary(r: dict[str, Any]) -> None:
    """Print the act latencies, the switch times and the targets on the console."""
    w, ip = r["wire"], r["inproc"]
    act = [[row, *_us(w[row])] for row, *_ in (*WIRE_ROWS, (MTLS_ROW,), *CLIENT_POLL_ROWS) if row in w]
    act += [[f"in-process {k}", *_us(ip[k])] for k in ("merged", "unmerged", "gaps")]
    cc = r.get("check_cost") or {}
    act += [[f"in-process act, {k} (check cost)", *_us(cc[k])] for k in ("checked", "unchecked") if k in cc]
    act.append(["SB3 policy.predict", *_us(r["sb3_predict"])])
    print_table(f"act latency ({r['n']} requests per row)", _LAT_HEADER, act, caption=r["machine"])
    switch = [
        ["select, cached (server)", *_ms(w["select_cached"])],
        ["select, cached (round trip)", *_ms(w["select_cached_rtt"])],
        ["select, cold (server)", *_ms(r["select_cold"])],
        ["SB3 PPO.load + VecNormalize.load", *_ms(r["sb3_switch"])],
    ]
    print_table("switch", ("switch", "p50 (ms)", "p99 (ms)", "n"), switch)
    flags = [[k, "met" if v else "not met"] for k, v in r["targets"].items() if isinstance(v, bool)]
    print_table("targets", ("target", "result"), flags, "ll")


# --------------------------------------------------------------------------- the act path under load

_LOAD_HEADER = ("path", "idle p50 (µs)", "idle p99 (µs)", "loaded p50 (µs)", "loaded p99 (µs)", "errors")


def _load_labels() -> dict[str, str]:
    return {
        "act": "**`policylib serve` act**, as shipped (act thread, FIFO hand-off, default poll window, its spin "
        "backing off under contention)",
        "act_callback": "the same act inside a zenoh queryable callback (decode, `Runtime.act`, reply on Zenoh's "
        "thread; no hand-off)",
        "websocket": "websocket + msgpack, as openpi serves (`websockets` asyncio server, one connection)",
        "grpc": f"gRPC unary, bytes in and out, as LeRobot's async inference (`grpcio`, {GRPC_WORKERS} workers)",
        "echo": "raw zenoh-python query/reply echo, same payload sizes (**the floor**)",
        "websocket_echo": "the websocket server answering ready-made replies of the same size, no act (the "
        "websocket's floor)",
        "act_block": "lever: the shipped act with `--poll-us 0` (the act thread never spins)",
        "act_lowlatency": "lever: the shipped act over zenoh's low-latency unicast transport, QoS off "
        "(`transport/unicast/lowlatency`, both ends)",
        "act_zenoh_runtime": f"lever: the shipped act, the server with `ZENOH_RUNTIME='{ZENOH_RUNTIME}'`",
        "act_zenoh_default_runtime": "lever: the shipped act, the server on zenoh's default runtimes "
        "(`ZENOH_RUNTIME='()'`: each role on threads of its own, not policylib's one runtime thread)",
        "act_switch": f"lever: the shipped act, the server with `sys.setswitchinterval({SWITCH_INTERVAL_S:g})`",
        "act_nice": f"lever: the shipped act, the server at niceness {NICE} (client and load at 0)",
        "act_fifo": f"lever: the shipped act, the server under `SCHED_FIFO` priority {FIFO_PRIORITY}",
        "act_block_lowlatency": "levers combined: `--poll-us 0` and the low-latency transport",
        "act_callback_lowlatency": "levers combined: the act inside a zenoh callback, the low-latency transport",
        "act_spin": "lever: the act thread's spin (`--poll-us 1000`) without its back-off under contention",
        "act_backoff": "lever: the spin (`--poll-us 1000`) that backs off while it loses the CPU (`SpinBackoff`)",
        "act_backoff_lowlatency": "levers combined: the spin that backs off and the low-latency transport",
    }


def _load_cells(load: dict[str, Any], name: str) -> list[str]:
    """p50 and p99 of one path per condition, and its errors (client and server side)."""
    if name in load.get("unavailable", {}):
        return ["-", "-", "-", "-", f"not measured: {load['unavailable'][name]}"]
    errs = sum(load[c]["client_errors"].get(name, 0) for c in CONDITIONS if c in load)
    errs += load.get("server_errors", {}).get(name, 0)
    return [*(cell for c in CONDITIONS for cell in _us((load.get(c) or {}).get(name))), str(errs)]


def _load_table(load: dict[str, Any], names: tuple[str, ...]) -> list[list[str]]:
    labels = _load_labels()
    return [[labels[name], *_load_cells(load, name)] for name in names if name in load["rows"]]


def _load_target_lines(load: dict[str, Any]) -> list[str]:
    t, lines = load["targets"], []
    for key, what in (
        ("act_vs_websocket_p50", f"act p50 <= {LOAD_TARGETS['act_vs_websocket_p50']:g}x the websocket p50"),
        ("act_vs_echo_p99", f"act p99 <= {LOAD_TARGETS['act_vs_echo_p99']:g}x the raw echo p99"),
    ):
        parts = [
            f"{cond} {t[f'{cond}_{key}']:.2f}x -- {met(t[f'{cond}_{key}_ok'])}"
            for cond in CONDITIONS
            if f"{cond}_{key}" in t
        ]
        lines.append(f"- {what}: {'; '.join(parts) or 'not measured'}")
    floors = [
        f"{cond} {t[f'{cond}_echo_vs_websocket_echo_p50']:.2f}x"
        for cond in CONDITIONS
        if f"{cond}_echo_vs_websocket_echo_p50" in t
    ]
    if floors:
        lines.append(
            f"- the floors, no target: the raw zenoh echo's p50 against the websocket echo's: {'; '.join(floors)}"
        )
    if "idle_act_p99_ok" in t:
        p99 = load["idle"]["act"]["p99"] / 1e3
        lines.append(
            f"- idle act p99 <= {LOAD_TARGETS['idle_act_p99_ms']:g} ms: {p99:.3f} ms -- {met(t['idle_act_p99_ok'])}"
        )
    return lines


def load_markdown(r: dict[str, Any]) -> str:
    """The markdown of the ``serve-load`` section from the figures of :func:`benchmarks.serve_load.measure_load`."""
    load = r["load"]
    cpus = ", ".join(map(str, load["cpus"]))
    return "\n".join(
        [
            f"Run {r['date']} on {r['machine']}.",
            "",
            f"{load['n']} requests per path and condition, the paths interleaved in blocks of {load['block']} in "
            "rotating order. Every server holds the project's `Runtime` on the same store and serves the same task; "
            "the first action of every path was checked against the in-process runtime's. *idle*: the machine as "
            f"it was (load above); *loaded*: beside one pure-Python busy loop per CPU (CPUs {cpus}, each pinned), "
            "started by the benchmark after the idle rows and stopped at the end. Every zenoh process (the servers, "
            "the echo, the client) runs zenoh's runtimes on one thread, as policylib's sessions do, unless its row "
            "says otherwise. The peers come first, then the "
            'levers: the shipped act with one change each, then two combined (docs/performance-notes.md, "Serving '
            'levers").',
            "",
            *md_table(_LOAD_HEADER, _load_table(load, (*PEER_ROWS, *LEVER_ROWS))),
            "",
            "Targets:",
            "",
            *_load_target_lines(load),
        ]
    )


def print_load_summary(r: dict[str, Any]) -> None:
    """Print the act latencies idle and loaded, and the verdicts on the targets, on the console."""
    load = r["load"]
    rows = [[name, *_load_cells(load, name)] for name in load["rows"]]
    print_table(f"act under load ({load['n']} requests per path)", _LOAD_HEADER, rows, caption=r["machine"])
    flags = [[k, "met" if v else "not met"] for k, v in load["targets"].items() if isinstance(v, bool)]
    print_table("targets under load", ("target", "result"), flags, "ll")
