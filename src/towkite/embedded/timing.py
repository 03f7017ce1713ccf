"""Time on target: instruction counts of the EKF, the network and the frame handling, and the host round trip.

The firmware is fed the measurements of a host closed loop open loop; SysTick counts under QEMU's ``-icount``
divided by the measured ticks per instruction give instruction counts, and an assumed cycles per instruction at
the configured clock gives milliseconds on the chip (:func:`measure_timing`). The host's round trip per HIL
step is measured in a closed loop through the firmware (:func:`round_trip_benchmark`).
:func:`firmware_timing` makes both artifacts of rule ``firmware_timing``; a firmware that misses its real-time
deadline at the configured clock fails it (:func:`check_deadline`).

Times on the chip are named ``*_ms_at_clock``: milliseconds at the clock the file records (``clock_mhz``, config
``firmware.clock_mhz``; ``clock_hz`` beside it), whatever that clock is.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from towkite import paper
from towkite.embedded.qemu import REPLY_POLL_S
from towkite.embedded.session import HilSettings, instructions_to_ms, replay
from towkite.embedded.targets import meets_targets
from towkite.model import KiteModel, KiteParameters
from towkite.policy.controller import NetworkController
from towkite.sim.closed_loop import HostFeedback, LoopTiming, initial_estimate, simulate_run
from towkite.sim.draws import DrawBoxes, RunDraw, draw_run
from towkite.sim.ekf import KiteEKF

__all__ = ["SLACK_PERIOD_MS", "TIMING_TARGETS_MS", "TIMING_MEASURED_KEYS", "TIMING_FIGURES", "SLACK_KEYS",
           "ROUND_TRIP_TARGET_MS", "TIMING_DRAW_SET", "DeadlineMissed", "measure_timing", "check_deadline",
           "round_trip_benchmark", "firmware_timing"]

#: The paper's real-time check is made at t_c = 50 ms, whatever t_e or t_c the config runs:
#: ``slack_ms_at_50ms`` = SLACK_PERIOD_MS − (EKF + network + frame handling) [ms].
SLACK_PERIOD_MS = paper.SLACK_PERIOD_MS
#: Time-on-target targets [ms at the configured clock]: key of ``timing.json``'s ``targets`` → measured key.
TIMING_TARGETS_MS = {"ekf_ms": 1.5, "nn_ms": 1.0, "nnq_ms": 0.1}
TIMING_MEASURED_KEYS = {"ekf_ms": "ekf_ms_at_clock", "nn_ms": "nn_ms_at_clock", "nnq_ms": "nnq_ms_at_clock"}
#: The figures of ``timing.json`` its readers rely on, each a finite number (:mod:`towkite.embedded.summary`); the
#: ``*_ms_at_clock`` times are at ``clock_mhz`` (= ``clock_hz`` / 1e6).
TIMING_FIGURES = ("clock_hz", "clock_mhz", "cpi_assumed", "ticks_per_instruction", "ekf_instructions",
                  "ekf_ms_at_clock", "nn_instructions", "nn_ms_at_clock", "nnq_instructions", "nnq_ms_at_clock",
                  "frame_ms_at_clock", "slack_ms_at_50ms")
#: The slack of each image in ``timing.json`` (float network, Q15 network), which :func:`check_deadline` requires ≥ 0.
SLACK_KEYS = {"slack_ms_at_50ms": "the float image", "slack_ms_at_50ms_q": "the Q15 image"}
#: Target of the host's median round trip per HIL step [ms].
ROUND_TRIP_TARGET_MS = 1.0
#: The draw set of the timing run (one run of its own, drawn as the campaigns draw theirs).
TIMING_DRAW_SET = "firmware_timing"


class DeadlineMissed(ValueError):
    """The firmware's EKF, network and frame handling take longer than the real-time period at the configured
    clock."""


def measure_timing(elf: Path | str, elf_q: Path | str | None, y: np.ndarray, x0: Sequence[float], *,
                   control_every: int, settings: HilSettings) -> dict[str, Any]:
    """Instruction counts of the EKF, the network(s) and the frame handling on the target.

    The firmware is fed the measurement sequence ``y`` (n, 2) [rad] open loop from the estimate ``x0``, with the
    controller every ``control_every`` steps. Counts are SysTick ticks under ``-icount shift`` divided by the
    measured ticks per instruction; times assume ``settings.cpi`` cycles per instruction at ``settings.clock_hz``.
    The slack is the paper's real-time check at t_c = :data:`SLACK_PERIOD_MS`, independent of the loop's t_e.

    Returns
    -------
    dict
        The measured part of ``timing.json`` (maxima over the run, medians beside them; ``nnq_*`` only with
        ``elf_q``); times ``*_ms_at_clock`` [ms] at ``clock_mhz``.
    """
    clock_hz, cpi = settings.clock_hz, settings.cpi
    ctrl = (np.arange(len(y)) % int(control_every)) == 0
    res: dict[str, Any] = {"cpi_assumed": float(cpi), "clock_hz": float(clock_hz),
                           "clock_mhz": float(clock_hz) / 1e6, "icount_shift": int(settings.icount_shift),
                           "steps": int(len(y)),
                           "control_every": int(control_every), "slack_period_ms": SLACK_PERIOD_MS}
    for tag, path in (("nn", elf), ("nnq", elf_q)):
        if path is None:
            continue
        with settings.session(path) as s:
            out = replay(s, x0, y, ctrl)
            stats = s.target.stats()
            tpi = s.ticks_per_instruction
        ekf = out["ticks_ekf"] / tpi
        nn = out["ticks_nn"][ctrl] / tpi
        frame = out["ticks_frame"][1:] / tpi if len(y) > 1 else out["ticks_frame"] / tpi
        res[f"{tag}_instructions"] = int(round(float(np.max(nn))))
        res[f"{tag}_instructions_median"] = int(round(float(np.median(nn))))
        res[f"{tag}_ms_at_clock"] = instructions_to_ms(np.max(nn), clock_hz, cpi)
        res[f"{tag}_stack_high_water"] = int(stats.stack_high_water)
        if tag == "nn":
            res["ticks_per_instruction"] = float(tpi)
            res["ekf_instructions"] = int(round(float(np.max(ekf))))
            res["ekf_instructions_median"] = int(round(float(np.median(ekf))))
            res["ekf_ms_at_clock"] = instructions_to_ms(np.max(ekf), clock_hz, cpi)
            res["frame_instructions"] = int(round(float(np.max(frame))))
            res["frame_ms_at_clock"] = instructions_to_ms(np.max(frame), clock_hz, cpi)
        busy = res["ekf_ms_at_clock"] + res[f"{tag}_ms_at_clock"] + res["frame_ms_at_clock"]
        res["slack_ms_at_50ms" if tag == "nn" else "slack_ms_at_50ms_q"] = float(SLACK_PERIOD_MS - busy)
    return res


def check_deadline(timing: Mapping[str, Any], artifact: str) -> None:
    """Refuse a firmware that misses its real-time deadline at the configured clock.

    The EKF, the network and the frame handling of one step must fit the paper's period :data:`SLACK_PERIOD_MS` at
    the clock the counts were converted for: every slack of :data:`SLACK_KEYS` in ``timing`` must be ≥ 0.

    Parameters
    ----------
    timing : mapping
        :func:`measure_timing`'s figures (``clock_mhz``, ``cpi_assumed``, ``slack_period_ms``, the slacks).
    artifact : str
        The ``timing.json`` being made, named in the error.

    Raises
    ------
    DeadlineMissed
        Naming the image, ``firmware.clock_mhz``, the slack, the period and the clock that would meet it (the busy
        time scales as 1 / clock).
    """
    clock_mhz, period = float(timing["clock_mhz"]), float(timing["slack_period_ms"])
    for key, image in SLACK_KEYS.items():
        slack = timing.get(key)
        if slack is None or float(slack) >= 0.0:
            continue
        busy = period - float(slack)
        need = math.ceil(clock_mhz * busy / period * 10.0) / 10.0
        raise DeadlineMissed(
            f"{artifact}: {image} misses its real-time deadline at firmware.clock_mhz = {clock_mhz:g}: its EKF, "
            f"network and frame handling take {busy:.3g} ms at {clock_mhz:g} MHz and "
            f"{float(timing['cpi_assumed']):g} cycles per instruction (firmware.cpi_assumed), a slack ({key}) of "
            f"{float(slack):.3g} ms against the {period:g} ms period. Set firmware.clock_mhz to at least {need:g} "
            f"(the paper's chip runs at {paper.CLOCK_HZ / 1e6:g} MHz), or firmware.cpi_assumed lower if the chip "
            "needs fewer cycles per instruction")


def _cpu_s(pid: int) -> float:
    """CPU time [s] of process ``pid``, all its threads, user + system (from /proc; NaN where unreadable)."""
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")


def round_trip_benchmark(elf: Path | str, settings: HilSettings, model: KiteModel, draw: RunDraw,
                         x_hat0: Sequence[float], loop: LoopTiming, noise_std: float, plant_substeps: int,
                         meta: Mapping[str, Any], artifact: str) -> dict[str, Any]:
    """Host round trip per HIL step, in a closed loop through the firmware with the controller every step.

    The host polls for each reply (:data:`~towkite.embedded.qemu.REPLY_POLL_S`, whatever ``settings.spin_s``
    says): the benchmark measures the protocol's latency, not a core's wake-up. QEMU's CPU time per step (all
    its threads) and the load average are recorded beside it: on a busy machine the wall time is bounded by the
    CPU the emulator gets, not by the protocol.

    Returns
    -------
    dict
        Round-trip median, 95th percentile, minimum and maximum [ms], the target, QEMU's CPU per step [ms], the
        machine's load and cores, the QEMU arguments and ``meets_targets`` (warned about under ``artifact``).
    """
    polled = dataclasses.replace(settings, spin_s=REPLY_POLL_S)
    with polled.session(elf) as s:
        fb = s.feedback(x_hat0)
        cpu0 = _cpu_s(s.target.proc.pid)
        simulate_run(model, draw, fb, loop, noise_std, plant_substeps, dict(meta))
        cpu1 = _cpu_s(s.target.proc.pid)
    rt = np.asarray(fb.round_trip_s) * 1e3
    bench = {"round_trip_ms_median": float(np.median(rt)), "round_trip_ms_p95": float(np.percentile(rt, 95)),
             "round_trip_ms_min": float(np.min(rt)), "round_trip_ms_max": float(np.max(rt)), "steps": int(len(rt)),
             "target_ms_median": ROUND_TRIP_TARGET_MS, "controller_every_step": True,
             "qemu_cpu_ms_per_step": float((cpu1 - cpu0) / len(rt) * 1e3),
             "load_average_1min": float(os.getloadavg()[0]), "cpu_count": int(os.cpu_count() or 0),
             "qemu_args": " ".join(s.target.command("SOCKET")[1:-2]),
             "guest_rx_wait": "wfi (UART RX interrupt pending, masked by PRIMASK)"}
    bench["meets_targets"] = meets_targets(bench, {"round_trip_ms_median": ROUND_TRIP_TARGET_MS}, artifact)
    return bench


def firmware_timing(*, elf: Path | str, elf_q: Path | str, weights: Path | str, settings: HilSettings,
                    steps: int, kite: Mapping[str, Any], ekf: Mapping[str, Any], sim: Mapping[str, Any], seed: int,
                    draws: Mapping[str, Any], timing_artifact: str,
                    bench_artifact: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """``timing.json`` and the host round-trip benchmark of one network's firmware.

    One run of the draw set :data:`TIMING_DRAW_SET` (run 0), ``steps`` steps of t_e with the controller every
    step and the paper's measurement noise: its measurement sequence comes from a host closed loop (float64 EKF
    and network, as the campaigns run it) and is replayed on both images for the instruction counts; then the
    same draw runs in closed loop through the float image for the round trip.

    Parameters
    ----------
    elf, elf_q : path
        Float and Q15 firmware images.
    weights : path
        The network's ``weights.json`` (the host twin).
    settings : HilSettings
        How QEMU runs and the chip the counts are converted for (config ``firmware``).
    steps : int
        Steps of the run (config ``firmware.timing_steps``).
    kite, ekf, sim, draws : mapping
        The config's ``kite`` (parameters), ``ekf`` (``Q``, ``R``, ``P0``, ``E0_init``, ``v0_init``), ``sim``
        (``t_e`` [s], ``plant_substeps``) and ``draws`` sections.
    seed : int
        The config's ``seed``.
    timing_artifact, bench_artifact : str
        Names of the two outputs, for the warning of a missed target.

    Returns
    -------
    (dict, dict)
        The content of ``timing.json`` (:func:`measure_timing`, the paper's figures, the targets and
        ``meets_targets``) and of the round-trip benchmark (:func:`round_trip_benchmark`).

    Raises
    ------
    DeadlineMissed
        If an image misses the real-time deadline at the configured clock (:func:`check_deadline`); the round trip
        is not measured then.
    """
    model = KiteModel(KiteParameters(**kite))
    draw = draw_run(int(seed), TIMING_DRAW_SET, 0, DrawBoxes.from_config(draws))
    x_hat0 = initial_estimate(draw, ekf["P0"], ekf["E0_init"], ekf["v0_init"])
    loop = LoopTiming(t_e=float(sim["t_e"]), n_steps=int(steps), control_every=1)
    meta = {"campaign": TIMING_DRAW_SET, "eta": 0.0, "controller": "nn"}
    noise_std = paper.NOISE_STD
    substeps = int(sim["plant_substeps"])

    # The measurement sequence of a host closed loop (float64 EKF + network, the campaigns' HostFeedback).
    host = HostFeedback(KiteEKF(model, sim["t_e"], ekf["Q"], ekf["R"], ekf["P0"], x_hat0), NetworkController(weights))
    run = simulate_run(model, draw, host, loop, noise_std, substeps, meta)
    timing = measure_timing(elf, elf_q, run[["y_theta", "y_phi"]].to_numpy(dtype=float), x_hat0, control_every=1,
                            settings=settings)
    check_deadline(timing, timing_artifact)
    timing["paper"] = {k: paper.TEXT[k] for k in ("ekf_ms", "nn_ms", "slack_ms_at_50ms")}
    timing["targets"] = dict(TIMING_TARGETS_MS)
    timing["meets_targets"] = meets_targets(timing, TIMING_TARGETS_MS, timing_artifact, keys=TIMING_MEASURED_KEYS)

    bench = round_trip_benchmark(elf, settings, model, draw, x_hat0, loop, noise_std, substeps, meta, bench_artifact)
    return timing, bench
