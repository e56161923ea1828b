"""experiments/bench/gemm_align.py: the padded products compute the unpadded ones (CPU)."""

from experiments.bench.gemm_align import FORMS, bench_shape


def test_padded_products_equal_the_unpadded_ones():
    rows = bench_shape(12, 13, 16, [1, 8], reps=1)
    assert [(r["form"], r["multiple"]) for r in rows] == [(f, m) for f in FORMS for m in (1, 8)]
    assert {r["k_padded"] for r in rows} == {13, 16}
    for r in rows:
        assert r["rel_diff_vs_first"] < 1e-6 and r["ms"] > 0.0
