"""The README.md of a deployment bundle, written from the pipeline's data.

What the controller expects (units, the rates t_e and t_c, the measurement and state order), what its return
codes and the firmware's NACKs mean, the certified firmware's footprint and time on target (``size.json``,
``timing.json``), and the certificates it carries (``guarantee.json``): their bound, confidence, draws and run
length, and what they do not cover. Every number is read from those inputs; the codes come from
:mod:`towkite.embedded.protocol`. :func:`bundle_readme` is the one entry point.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from towkite.embedded.protocol import NACK_CODES, NACK_REASONS, STEP_STATUS, STEP_Y_ABS_MAX_RAD

__all__ = ["BundleFacts", "NACK_WHEN", "bundle_readme", "certificate_sentence"]

#: When the certified firmware answers a request with each NACK (its main loop, firmware/src/main.c).
NACK_WHEN = {
    "NACK_BAD_CRC": "a frame whose CRC-16 does not match: dropped, never acted on",
    "NACK_BAD_HEADER": "an unknown message type, or a length wrong for the type",
    "NACK_SEQUENCE": "a STEP whose index k is neither the next one nor a repeat of the last one",
    "NACK_NOT_READY": "a STEP before the first RESET",
    "NACK_BAD_VALUE": ("a STEP with a non-finite measurement (before the filter is touched), a RESET with a "
                       "non-finite estimate, or a step whose EKF update or network met a non-finite value "
                       "(node_step returned -1)"),
    "NACK_OUT_OF_RANGE": f"a STEP with |y| > {STEP_Y_ABS_MAX_RAD:g} rad (STEP_Y_ABS_MAX), before the filter is touched",
}

#: The draw boxes of the config's ``draws`` section, in the order and words of the README: key → (name, unit).
_DRAWS = {"E0": ("glide ratio E0", "-"), "v_m": ("mean wind v_m", "m/s"), "v_A": ("wind amplitude v_A", "m/s"),
          "v_f": ("wind frequency v_f", "1/s"), "v_off": ("wind phase v_off", "rad"),
          "theta0": ("initial θ", "rad"), "phi0": ("initial φ", "rad"), "psi0": ("initial ψ", "rad")}


@dataclass(frozen=True)
class BundleFacts:
    """What a bundle's README states, gathered by :func:`towkite.embedded.bundle.make_bundle`.

    Attributes
    ----------
    name : str
        The bundle's name (its tarball without ``.tar.gz``, its top directory).
    model : str
        The network's name (config ``models``).
    weights : mapping
        Its ``weights.json`` (``features``, ``wrap_psi``, ``u_max``, ``layers``).
    weights_sha256 : str
        SHA-256 of that file.
    t_e : float
        Estimator step [s] (config ``sim.t_e``).
    ekf : mapping
        The config's ``ekf`` section (``R``, ``E0_init``, ``v0_init``).
    draws : mapping
        The config's ``draws`` section: the boxes the certificates' runs were drawn from.
    h_min : float
        Minimum height [m] (config ``kite.h_min``).
    size : mapping
        The certified firmware's ``size.json`` [B].
    timing : mapping
        Its ``timing.json``.
    certificates : sequence of mapping
        The entries of ``guarantee.json``'s ``certificates`` that flew this network.
    """

    name: str
    model: str
    weights: Mapping[str, Any]
    weights_sha256: str
    t_e: float
    ekf: Mapping[str, Any]
    draws: Mapping[str, Sequence[float]]
    h_min: float
    size: Mapping[str, Any]
    timing: Mapping[str, Any]
    certificates: Sequence[Mapping[str, Any]]


def _g(value: Any, digits: int = 4) -> str:
    return "–" if value is None else f"{float(value):.{digits}g}"


def _pct(value: Any) -> str:
    return "–" if value is None else f"{round(100.0 * float(value), 4):g} %"


def _ms(value: Any) -> str:
    return "–" if value is None else f"{float(value):.3g} ms"


def _t_c(facts: BundleFacts) -> float | None:
    """The t_c [s] the certificates flew (the firmware one first), None without a certificate."""
    certs = sorted(facts.certificates, key=lambda c: c.get("source") != "hil")
    return float(certs[0]["t_c"]) if certs else None


def certificate_sentence(cert: Mapping[str, Any], h_min: float) -> str:
    """One certificate of ``guarantee.json`` in one sentence: its bound, confidence, registration and verdict.

    A certificate whose ledger field ``registered`` is false is an *unregistered attempt* (the ledger's claims do
    not apply to it); one without ledger fields is said to lack them.
    """
    conf = cert.get("confidence")
    registered = cert.get("registered")
    lower, target = cert.get("p_sat_lower"), cert.get("target")
    bound = (f"P(h ≥ {h_min:g} m over a whole run) ≥ {_g(lower)} at confidence {_pct(conf)}"
             + (f" (δ = {_g(cert['delta'])})" if cert.get("delta") is not None else ""))
    verdict = ("passed" if cert.get("passed") else "did not pass") + f" its target p ≥ {_g(target)}"
    if registered is False:
        ledger = "an unregistered attempt: it reproduces no registered statement, so the ledger's claims do not apply"
    elif registered is None:
        ledger = "guarantee.json records no ledger fields for it"
    else:
        ledger = f"the registered statement `{cert.get('statement')}` (ledger row {cert.get('ledger_row')})"
        if cert.get("family_confidence") is not None:
            ledger += (f"; with every statement of its family `{cert.get('family')}` "
                       f"({cert.get('family_statements', '–')} registered) it holds with ≥ "
                       f"{_pct(cert['family_confidence'])}")
        if cert.get("reproduces") is False:
            ledger += "; this flight differs from the ledger's recorded result"
    return (f"Certificate `{cert['name']}` ({cert.get('satisfied', '–')} of {cert.get('runs', '–')} runs kept "
            f"h ≥ h_min): {bound}; it {verdict}. It is {ledger}.")


def _flown_by(cert: Mapping[str, Any]) -> str:
    if cert.get("source") == "hil":
        image = cert.get("image_sha256")
        return ("this C (the float network) as firmware under QEMU in the loop"
                + (f", image SHA-256 `{image}`" if image else ""))
    return "the same weights as the host's float64 Python controller, not this C"


def _certificates(facts: BundleFacts) -> list[str]:
    if not facts.certificates:
        return ["No certificate of `guarantee.json` flew this network: the bundle carries no claim."]
    lines = []
    for c in facts.certificates:
        lines += [f"### `{c['name']}`", "", certificate_sentence(c, facts.h_min), "",
                  f"- flown by: {_flown_by(c)}",
                  f"- runs: {c.get('runs', '–')} of {_g(c.get('duration_s'))} s each, draw set `{c.get('draw_set')}` "
                  "(fresh draws: no other campaign or certificate used them)",
                  f"- loop: t_c = {_g(c.get('t_c'))} s, backoff η = {_g(c.get('eta'))} m on h ≥ h_min + η, "
                  f"measurement noise N(0, σ²) with σ = {_g(c.get('noise_std'))} rad on θ and φ",
                  f"- network: `{c.get('model')}`, weights.json SHA-256 `{c.get('network_sha256')}`", ""]
    lines += ["Every run drew, uniformly and independently:", ""]
    lines += [f"- {label}: [{_g(facts.draws[k][0])}, {_g(facts.draws[k][1])}] {unit}"
              for k, (label, unit) in _DRAWS.items() if k in facts.draws]
    lines += ["", "with wind v0(t) = v_m + v_A sin(2π v_f t + v_off) and the filter started within N(0, P0) of the "
              f"true angles, E0 = {_g(facts.ekf.get('E0_init'))}, v0 = {_g(facts.ekf.get('v0_init'))} m/s.", "",
              "**What the certificates do not cover**: runs longer than their run length, draws outside those boxes, "
              "another t_c, η or noise level, another plant than the simulated kite model, the Q15 build "
              "(`NN=q15`, never certified), other compilers or flags than the firmware's, the NACK paths (no "
              "certificate run met one: the host stops a run at any NACK but a retried bad CRC), and the timing "
              "of a real chip (QEMU counts instructions). A certificate's "
              "bound is a statement about the probability over those draws, not about any single run.", ""]
    return lines


def _cell(text: str) -> str:
    """``text`` as a Markdown table cell (its pipes escaped)."""
    return text.replace("|", "\\|")


def _status_codes() -> list[str]:
    lines = ["## Return codes", "",
             "- `node_step`: `0`, or `-1` when the EKF update produced a non-finite value (the update is not "
             "applied; a step k > 0 has already applied its prediction) or the network met one (u and u_prev stay "
             "as they were). The certified firmware answers `-1` with NACK_BAD_VALUE and does not advance k.",
             "- `controller_eval`, `nn_forward_f32`, `nn_forward_q15`: `NN_OK` (0) or `NN_ERR_NOT_FINITE` (-1; *u "
             "unchanged).",
             "- `ekf_update`: `0`, or `-1` if the result is not finite (the state is left unchanged).", "",
             "The firmware's wire protocol (`src/protocol.h`, frames `A5 5A type len payload crc16`): a STEP reply's "
             "status is " + ", ".join(f"`{code}` ({name})" for code, name in sorted(STEP_STATUS.items()))
             + "; a refused request gets a NACK whose first byte is the reason:", "",
             "| code | name | meaning | sent for |", "|---|---|---|---|"]
    for name, code in sorted(NACK_CODES.items(), key=lambda kv: kv[1]):
        lines.append(f"| {code} | `{name}` | {_cell(NACK_REASONS[code])} | {_cell(NACK_WHEN[name])} |")
    lines += ["", "`example/main.c` applies the same checks before `node_step` and prints `k nack <code>`.", ""]
    return lines


def _b(value: Any) -> str:
    return "–" if value is None else f"{int(value):,}"


def _work(t: Mapping[str, Any], tag: str) -> str:
    """``<n> instructions ≈ <n × cpi> cycles, <ms>`` of one part of ``timing.json`` (``ekf``, ``nn``, ``nnq``)."""
    n, cpi = t.get(f"{tag}_instructions"), t.get("cpi_assumed")
    if n is None:
        return "–"
    cycles = f" ≈ {_b(round(float(n) * float(cpi)))} cycles" if cpi is not None else ""
    return f"{_b(n)} instructions{cycles}, {_ms(t.get(f'{tag}_ms_at_clock'))}"


def _footprint(facts: BundleFacts) -> list[str]:
    s, t = facts.size, facts.timing
    q = s.get("q15") or {}
    clock = float(t["clock_hz"]) / 1e6 if t.get("clock_hz") else None
    return [
        "## Footprint and time on target", "",
        "Figures of the certified firmware image (with its startup, UART driver and wire protocol, so an upper "
        "bound for this code alone), from `size.json` and `timing.json` (1 kB = 1000 B):", "",
        "| quantity | float network | Q15 network |", "|---|---|---|",
        f"| flash (text + data) [B] | {_b(s.get('flash_bytes'))} | {_b(q.get('flash_bytes'))} |",
        f"| static RAM (data + bss) [B] | {_b(s.get('ram_static_bytes'))} | {_b(q.get('ram_static_bytes'))} |",
        f"| stack high-water mark [B] (of {_b(s.get('stack_reserve'))} reserved) | {_b(s.get('stack_high_water'))} "
        f"| {_b(q.get('stack_high_water'))} |",
        f"| EKF step | {_work(t, 'ekf')} | the same |",
        f"| network call | {_work(t, 'nn')} | {_work(t, 'nnq')} |",
        "",
        f"Times are the largest instruction counts over {t.get('steps', '–')} steps under QEMU (`-icount shift="
        f"{t.get('icount_shift', '–')}`) × {_g(t.get('cpi_assumed'))} cycles per instruction (assumed) at "
        f"{_g(clock)} MHz: an estimate for an Arm Cortex-M3, not a measurement of one. At t_c = "
        f"{_g(t.get('slack_period_ms'))} ms an EKF step, a network call and the frame handling leave "
        f"{_ms(t.get('slack_ms_at_50ms'))} of slack.", ""]


def bundle_readme(facts: BundleFacts, files: Sequence[str]) -> str:
    """The bundle's README.md.

    Parameters
    ----------
    facts : BundleFacts
        The data it states.
    files : sequence of str
        The bundle's files (paths inside its top directory), listed under "Contents".

    Returns
    -------
    str
        Markdown text, ending in a newline.
    """
    w = facts.weights
    t_c = _t_c(facts)
    every = None if t_c is None else round(t_c / facts.t_e)
    features = ", ".join(f"`{f}`" for f in w.get("features", []))
    dims = [len(layer["b"]) for layer in w.get("layers", [])]
    rate = (f"every {every} steps (t_c = {_g(t_c)} s, the rate the certificates flew)" if every is not None else
            "at the rate of your loop (no certificate states one)")
    lines = [
        f"# {facts.name}: the towing kite's estimator and controller, as certified", "",
        f"The EKF and the network `{facts.model}` (weights.json SHA-256 `{facts.weights_sha256}`; the bundle is "
        f"named by its first 12 hex digits) as C, the same files the certified firmware was built from, byte for "
        f"byte, with a Makefile and an example. Generated by the towkite pipeline from its artifacts.", "",
        "## What the controller expects", "",
        f"- Call `node_reset(x0)` once with the initial estimate x0 = [θ, φ, ψ, E0, v0] in [rad, rad, rad, -, "
        f"m/s] (floats); the certificates' runs started at the true angles plus N(0, P0) noise, E0 = "
        f"{_g(facts.ekf.get('E0_init'))}, v0 = {_g(facts.ekf.get('v0_init'))} m/s.",
        f"- Then call `node_step(k, control_now, y, &out)` every t_e = {_g(facts.t_e)} s, k = 0, 1, 2, … counting "
        f"from the reset, with the measurement y = [θ, φ] [rad] (tether elevation and azimuth, in that order; φ "
        f"not wrapped; the filter assumes noise variances R = {list(facts.ekf.get('R', []))} rad²).",
        f"- Set `control_now` {rate}, from k = 0 on; `out.u` is the input ũ to apply on [t_k, t_k + t_e), held "
        f"between controller calls, |ũ| ≤ {_g(w.get('u_max'))}. `out.x_hat` is the estimate after the update, "
        "`out.u_prev` the input before the latest call.",
        f"- The network reads [{features}] of the estimate" + (", with ψ̂ wrapped into [−π, π)"
                                                              if w.get("wrap_psi") else "")
        + f"; {len(dims)} layers of widths {dims} (tanh hidden layers, a linear output).",
        f"- Refuse a measurement that is not finite or has |y| > {STEP_Y_ABS_MAX_RAD:g} rad before `node_step`, "
        "as the firmware does (the next valid step then continues the run bit for bit).", "",
        "## Build", "",
        "```sh",
        "make host                       # build/host-float/example with gcc: the firmware's numbers on a PC",
        "build/host-float/example < steps.txt",
        "make arm                        # build/arm-float/libtowkite_controller.a and example.elf (Cortex-M3)",
        "make arm NN=q15                 # the fixed-point network (not certified)",
        "```", "",
        "The host build compiles with `-ffp-contract=off -fsingle-precision-constant -include src/fastmath.h`: "
        "IEEE single precision without contraction and the firmware's own sin/cos/tan, so it computes what the chip "
        "computes. The Cortex-M3 build uses the certified firmware's flags. `steps.txt` holds the initial "
        "estimate, then one line `ctrl y_theta y_phi` per step; the example prints `k ok u u_prev x_hat…` "
        "(hexadecimal floats, exact) per step.", "",
    ]
    lines += _status_codes()
    lines += _footprint(facts)
    lines += ["## The certificate", "",
              "`certificate/guarantee.json` is the pipeline's guarantee.json, byte for byte; the certificates in it "
              "that flew this network:", ""]
    lines += _certificates(facts)
    lines += ["## Contents", "", "`SHA256SUMS` lists the SHA-256 of every other file (`sha256sum -c SHA256SUMS`).",
              ""]
    lines += [f"- `{f}`" for f in sorted(files)]
    return "\n".join(lines) + "\n"
