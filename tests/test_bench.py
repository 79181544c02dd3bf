"""`umeda bench ...` at tiny sizes: JSON structure and sanity, not timings."""

import json

import numpy as np
import pytest
import torch
from flwr.app import Array
from typer.testing import CliRunner

from umeda_flwr.aggregation import modality_aware_average, npy_view
from umeda_flwr.bench.timing import interleaved, peak_memory_mb
from umeda_flwr.cli import app
from umeda_flwr.config import ModelConfig

runner = CliRunner()


def _bench(*args: str) -> dict:
    result = runner.invoke(app, ["bench", *args, "--json", "--quiet"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)  # exactly one JSON object on stdout


def _positive(*values: float) -> bool:
    return all(np.isfinite(v) and v > 0 for v in values)


def test_sglt_rows_cover_every_length_with_consistent_fields():
    out = _bench(
        "sglt", "--size", "default", "--lengths", "16,32", "--tokens", "64",
        "--repeats", "2", "--warmup", "0",
    )  # fmt: skip
    rows = out["rows"]
    assert [r["L"] for r in rows] == [16, 32]
    for r in rows:
        assert (r["d_model"], r["heads"], r["features"]) == (64, 4, 16)
        assert r["batch"] == 64 // r["L"]
        assert _positive(r["lat_ms"], r["sglt_ms"], r["softmax_ms"], r["sglt_over_lat"])
        lo, hi = r["sglt_over_lat_range"]
        assert lo <= r["sglt_over_lat"] <= hi
        assert r["softmax_over_sglt"] == pytest.approx(r["softmax_ms"] / r["sglt_ms"])
        for kind in ("lat", "sglt", "softmax"):
            assert r[f"{kind}_peak_mb"] > 0  # a step allocates activations and gradients
    assert out["config"]["device"] == "cpu" and out["config"]["tokens"] == 64


def test_spdp_rows_and_memory_grow_with_d():
    out = _bench("spdp", "--dims", "16,64", "--rank", "4", "--repeats", "3", "--warmup", "1")
    small, large = out["rows"]
    assert (small["d"], large["d"], small["rank"]) == (16, 64, 4)
    for r in out["rows"]:
        assert _positive(r["spdp_ms"], r["isotropic_ms"], r["basis_ms"])
    # The noise alone is d x d floats (16 KiB at d = 64): SP-DP draws two such blocks.
    assert large["spdp_peak_mb"] >= 2 * 64 * 64 * 4 / 2**20
    assert large["spdp_peak_mb"] > small["spdp_peak_mb"]


def test_diffgno_rows_grid_then_population():
    out = _bench(
        "diffgno", "--clients", "3,5", "--ranks", "2", "--populations", "10,50",
        "--population-clients", "3", "--d", "8", "--layers", "1", "--repeats", "1",
        "--warmup", "0",
    )  # fmt: skip
    keys = [(r["clients"], r["population"], r["rank"]) for r in out["rows"]]
    assert keys == [(3, 3, 2), (5, 5, 2), (3, 10, 2), (3, 50, 2)]
    assert all(_positive(r["aggregate_s"]) for r in out["rows"])
    assert out["config"]["d"] == 8 and out["config"]["layers"] == 1


def test_round_times_both_strategies_on_the_same_model():
    out = _bench(
        "round", "--clients", "3", "--rank", "2", "--model", "default", "--repeats", "2",
        "--warmup", "0",
    )  # fmt: skip
    assert _positive(out["umeda_round_s"], out["fedavg_round_s"], out["umeda_over_fedavg"])
    lo, hi = out["umeda_over_fedavg_range"]
    assert lo <= out["umeda_over_fedavg"] <= hi
    cfg = out["config"]
    assert cfg["clients"] == 3 and cfg["rank"] == 2 and cfg["kernel_blocks"] == 2
    assert cfg["model"]["d_model"] == 64 and cfg["parameters"] > 0


def test_local_step_times_every_variant_against_the_default():
    out = _bench("local-step", "--profiles", "B,A-wifi", "--steps", "1", "--repeats", "1",
                 "--warmup", "0")  # fmt: skip
    rows = out["rows"]
    assert [(r["profile"], r["variant"]) for r in rows] == [
        (p, v) for p in ("B", "A-wifi") for v in ("default", "features-32", "unfused-adamw")
    ]
    assert all(_positive(r["step_ms"], r["ratio"]) for r in rows)
    assert all(r["ratio"] == 1.0 for r in rows if r["variant"] == "default")
    assert out["config"]["steps"] == 1 and out["config"]["features"] == ModelConfig().features
    result = runner.invoke(app, ["bench", "local-step", "--profiles", "B,D", "--json"])
    assert result.exit_code != 0 and "unknown profiles ['D']" in result.output


def test_bench_rejects_a_missing_device_and_bad_lists():
    if not torch.cuda.is_available():
        result = runner.invoke(app, ["bench", "spdp", "--device", "cuda", "--json"])
        assert result.exit_code != 0 and "cuda" in result.output
    result = runner.invoke(app, ["bench", "sglt", "--lengths", "16,x", "--json"])
    assert result.exit_code != 0 and "--lengths" in result.output


def test_interleaved_calls_each_variant_warmup_plus_repeats_times():
    calls = {"a": 0, "b": 0}

    def bump(name):
        def f():
            calls[name] += 1

        return f

    out = interleaved({"a": bump("a"), "b": bump("b")}, repeats=4, warmup=2, reference="a")
    assert calls == {"a": 6, "b": 6}
    assert out["a"]["ratio"] == 1.0 and out["b"]["min_s"] <= out["b"]["median_s"]


def test_peak_memory_sees_a_large_temporary():
    small = peak_memory_mb(lambda: torch.ones(16), torch.device("cpu"))
    large = peak_memory_mb(lambda: torch.ones(4, 2**20).sum(), torch.device("cpu"))
    assert 15.5 <= large <= 17 and small < 0.01  # 16 MiB of float32 ones, freed after


@pytest.mark.parametrize(
    "array",
    [
        np.arange(12, dtype=np.float32).reshape(3, 4),
        np.zeros((), dtype=np.float64),
        np.arange(5, dtype=np.int64),
        np.array([True, False]),
    ],
)
def test_npy_view_reads_flower_arrays_without_copying(array):
    record = Array(array)
    view = npy_view(record.data, record.dtype, record.shape)
    np.testing.assert_array_equal(view, record.numpy())
    assert view.dtype == record.numpy().dtype and not view.flags.writeable


def test_npy_view_declines_what_it_cannot_view():
    fortran = Array(np.asfortranarray(np.ones((3, 4))))
    assert npy_view(fortran.data, fortran.dtype, fortran.shape) is None
    plain = Array(np.ones((3, 4), dtype=np.float32))
    assert npy_view(plain.data, plain.dtype, (4, 3)) is None  # shape not the header's
    assert npy_view(plain.data, "float64", plain.shape) is None
    assert npy_view(b"not an npy file", "float32", (1,)) is None


def test_modality_aware_average_matches_a_float64_reference_on_readonly_inputs():
    rng = np.random.default_rng(0)
    g = {"a": rng.normal(size=(7, 5)).astype(np.float32)}
    clients = []
    for _ in range(5):
        x = rng.normal(size=(7, 5)).astype(np.float32)
        x.flags.writeable = False
        clients.append({"a": x})
    w = rng.uniform(1, 10, size=5)
    out = modality_aware_average(g, clients, [{"a"}] * 5, list(w))
    ref = np.tensordot(w / w.sum(), np.stack([c["a"].astype(np.float64) for c in clients]), 1)
    np.testing.assert_allclose(out["a"], ref.astype(np.float32), rtol=1e-6, atol=1e-7)
    assert out["a"].dtype == np.float32
