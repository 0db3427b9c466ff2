"""tools/bench_transport.py keeps working (a smoke run; no timing is asserted)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

REPO = Path(__file__).resolve().parents[1]


def _bench() -> ModuleType:
    path = REPO / "tools" / "bench_transport.py"
    spec = importlib.util.spec_from_file_location("bench_transport", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_quantiles_are_nearest_rank() -> None:
    bench = _bench()
    values = [float(v) for v in range(1, 1001)]  # 1..1000
    assert bench._quantile(values, 0.5) == 500.0
    assert bench._quantile(values, 0.99) == 990.0
    assert bench._quantile(values, 0.999) == 999.0


@pytest.mark.parametrize(
    "transport", ["virtual", "slcan", "socketcand", "slcan-thread", "socketcand-thread"]
)
def test_every_transport_round_trips(transport: str) -> None:
    bench = _bench()
    with bench.open_transport(transport, bench.DEFAULT_RESPONDER) as bus:
        stats = bench.measure(bus, bench.EchoProbe(), 200, warmup=10, transport=transport)
    assert stats.count == 200 and stats.timeouts == 0
    assert 0.0 < stats.median_us <= stats.p99_us <= stats.p999_us <= stats.max_us
    assert "median µs" in bench.format_table([stats])
