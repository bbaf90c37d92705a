"""The examples run as a user runs them (small settings)."""

import importlib.util
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def load(name):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_compose_hetero_trains():
    example = load("compose_hetero")
    first = example.main(["--steps", "1"])
    last = example.main(["--steps", "15"])
    assert last < 0.5 * first


def test_cache_maps_forecasts_match_without_the_cache():
    rows = load("cache_maps").main(["--scenes", "2", "--repeats", "1"])
    assert len(rows) == 2
    for row in rows:
        assert row["agents"] > 0
        assert row["difference"] < 1e-3  # metres, float32


def test_plot_forecast_writes_a_small_png(tmp_path):
    out = load("plot_forecast").main(["--steps", "1", "--out", str(tmp_path / "forecast.png")])
    data = Path(out).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) < 200_000
