"""Every range the code enforces on a config value is the schema's range for that key, from one source.

The code's bound is a named constant where one exists (``TOL_MAX``, ``STACK_RESERVE_MIN``, ``ICOUNT_SHIFT_MAX``,
``SEED_MAX``, ``RANDOM_STATE_MAX``), else the literal of its check. For each known pair the test asserts that the
schema's bound is the code's, and probes the code just inside and just beyond it: so a bound changed on one side
only (the schema's ``stack_reserve >= 256`` against the linker's 1024, ``nmpc_solver.ipopt.tol`` in (0, 0.1] against
(0, 1)) fails here.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from typing import Any

import pytest
import yaml

from conftest import REPO
from towkite.embedded.firmware import STACK_RESERVE_MIN, build_firmware
from towkite.embedded.qemu import ICOUNT_SHIFT_MAX, QemuTarget
from towkite.model import KiteParameters
from towkite.nmpc.settings import TOL_MAX, NMPCSettings
from towkite.policy.training import TrainConfig
from towkite.sim.closed_loop import LoopTiming
from towkite.sim.draws import SEED_MAX, DrawBoxes, draw_run
from towkite.verify.psat import RANDOM_STATE_MAX

SCHEMA = yaml.safe_load((REPO / "workflow" / "schemas" / "config.schema.yaml").read_text())
SMOKE = yaml.safe_load((REPO / "config" / "smoke.yaml").read_text())


def schema_node(key: str) -> dict[str, Any]:
    """The schema of a dotted config key (``*``: any key of a named mapping), through ``$ref`` and nullable
    ``oneOf``."""
    node: dict[str, Any] = SCHEMA
    for part in key.split("."):
        node = _resolve(node)
        node = node["additionalProperties"] if part == "*" else node["properties"][part]
    return _resolve(node)


def _resolve(node: dict[str, Any]) -> dict[str, Any]:
    while True:
        if "$ref" in node:
            target = SCHEMA["$defs"][node["$ref"].rsplit("/", 1)[1]]
            local = {k: v for k, v in node.items() if k != "$ref"}
            node = {**target, **local, "properties": {**target.get("properties", {}), **local.get("properties", {})}}
        elif "oneOf" in node and "type" not in node:
            (node,) = [b for b in node["oneOf"] if b.get("type") != "null"]
        else:
            return node


def nmpc(key: str) -> Callable[[Any], object]:
    """The settings built with the dotted key ``key`` (``nmpc.horizon``, ``nmpc_solver.tree_ip.tol``) set to v."""
    def build(v: Any) -> object:
        config = copy.deepcopy(SMOKE)
        *parents, leaf = key.split(".")
        node = config
        for part in parents:
            node = node[part]
        node[leaf] = v
        return NMPCSettings.from_config(config)
    return build


def train(key: str) -> Callable[[Any], object]:
    return lambda v: TrainConfig.from_mapping({**SMOKE["train"], key: v, "u_max": 10.0})


def kite(key: str) -> Callable[[Any], object]:
    return lambda v: KiteParameters(**{**SMOKE["kite"], key: v})


def stack(value: int) -> object:
    return build_firmware(REPO / "firmware", "/nonexistent/gen", "/nonexistent/build", nn="float",
                          stack_reserve=value)


def icount(value: int) -> object:
    return QemuTarget(REPO / "pyproject.toml", icount_shift=value, timeout_s=1.0, spin_s=0.0)


def random_state(value: int) -> object:
    from sklearn.utils import check_random_state

    return check_random_state(value)


#: (config key, schema keyword, the code's bound, a call of the code that enforces it, probe inside too).
PAIRS = [
    *[(f"nmpc_solver.{solver}.{key}", keyword, bound, nmpc(f"nmpc_solver.{solver}.{key}"), True)
      for solver in ("tree_ip", "fatrop", "ipopt")
      for key, keyword, bound in (("tol", "exclusiveMinimum", 0), ("tol", "maximum", TOL_MAX),
                                  ("max_iter", "minimum", 1))],
    *[(f"nmpc_solver.{solver}.{key}", keyword, bound, nmpc(f"nmpc_solver.{solver}.{key}"), True)
      for solver in ("tree_ip", "fatrop") for key in ("mu_init", "bound_push")
      for keyword, bound in (("exclusiveMinimum", 0), ("exclusiveMaximum", 1))],
    ("nmpc.horizon", "minimum", 1, nmpc("nmpc.horizon"), True),
    ("nmpc.t_c", "exclusiveMinimum", 0, nmpc("nmpc.t_c"), True),
    ("train.layers", "minimum", 1, train("layers"), True),
    ("train.width", "minimum", 1, train("width"), True),
    ("train.batch_size", "minimum", 1, train("batch_size"), True),
    ("train.max_epochs", "minimum", 1, train("max_epochs"), True),
    ("train.patience", "minimum", 1, train("patience"), True),
    ("train.lr", "exclusiveMinimum", 0, train("lr"), True),
    ("train.val_fraction", "exclusiveMinimum", 0, train("val_fraction"), True),
    ("train.val_fraction", "exclusiveMaximum", 1, train("val_fraction"), True),
    ("train.seed", "minimum", 0, train("seed"), True),
    ("train.seed", "maximum", SEED_MAX, train("seed"), True),
    ("models.*.seed", "maximum", SEED_MAX, train("seed"), True),
    ("seed", "minimum", 0, lambda v: draw_run(v, "test", 0, DrawBoxes.from_config(SMOKE["draws"])), True),
    ("seed", "maximum", SEED_MAX, lambda v: draw_run(v, "test", 0, DrawBoxes.from_config(SMOKE["draws"])), True),
    ("kite.area", "exclusiveMinimum", 0, kite("area"), True),
    ("kite.tether_length", "exclusiveMinimum", 0, kite("tether_length"), True),
    ("kite.rho", "exclusiveMinimum", 0, kite("rho"), True),
    ("kite.u_max", "exclusiveMinimum", 0, kite("u_max"), True),
    ("sim.t_e", "exclusiveMinimum", 0, lambda v: LoopTiming.from_seconds(v, 1.0, 1.0), False),
    ("firmware.stack_reserve", "minimum", STACK_RESERVE_MIN, stack, False),
    ("firmware.icount_shift", "minimum", 0, icount, False),
    ("firmware.icount_shift", "maximum", ICOUNT_SHIFT_MAX, icount, False),
    ("verification.random_state", "maximum", RANDOM_STATE_MAX, random_state, True),
]


def _beyond(keyword: str, bound: float, integer: bool) -> float:
    if keyword in ("exclusiveMinimum", "exclusiveMaximum"):
        return bound
    step = -1 if keyword == "minimum" else 1
    return bound + step if integer else math.nextafter(bound, step * math.inf)


def _inside(keyword: str, bound: float, integer: bool) -> float:
    if keyword in ("minimum", "maximum"):
        return bound
    toward = math.inf if keyword == "exclusiveMinimum" else -math.inf
    return bound + (1 if toward > 0 else -1) if integer else math.nextafter(float(bound), toward)


@pytest.mark.parametrize("key, keyword, bound, code, probe_inside", PAIRS,
                         ids=[f"{p[0]}-{p[1]}" for p in PAIRS])
def test_the_schema_bound_is_the_code_bound(key, keyword, bound, code, probe_inside):
    node = schema_node(key)
    assert node.get(keyword) == bound, f"schema {key}: {keyword} = {node.get(keyword)!r}, the code's is {bound!r}"
    integer = node.get("type") == "integer"
    with pytest.raises(ValueError):
        code(_beyond(keyword, bound, integer))
    if probe_inside:
        code(_inside(keyword, bound, integer))


def test_the_linker_script_asserts_the_same_stack_reserve():
    assert f"__stack_size >= {STACK_RESERVE_MIN}" in (REPO / "firmware" / "linker.ld").read_text()


def test_the_code_messages_name_the_key_the_value_and_the_bound():
    with pytest.raises(ValueError, match=r"firmware.stack_reserve = 512 must be >= 1024 \[B\]"):
        stack(512)
    with pytest.raises(ValueError, match=r"nmpc_solver.ipopt.tol = 0.5 must lie in \(0, 0.1\]"):
        nmpc("nmpc_solver.ipopt.tol")(0.5)
    with pytest.raises(ValueError, match=f"train.seed = {2**64} must be an integer in \\[0, {SEED_MAX}\\]"):
        train("seed")(2**64)
