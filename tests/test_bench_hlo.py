"""experiments/bench/hlo.py counts every loop trip, where XLA's cost analysis does not."""

import jax
import jax.numpy as jnp

from experiments.bench.hlo import (
    census,
    costliest_instructions,
    instruction_scopes,
    kernel_bytes,
    kernel_kind,
    loop_census,
    matmul_flops,
    relayouts,
)


def test_counts_loop_trips_and_the_costliest_branch_only():
    x = jnp.ones((64, 64))
    w = jnp.ones((64, 24))
    one = 2 * 64**3

    def f(x, w, flag):
        y = jax.lax.fori_loop(0, 10, lambda i, y: jnp.tanh(y @ x), x)        # 10 trips
        y = jax.lax.cond(flag, lambda y: y @ x @ x, lambda y: y, y)           # 2 or 0 dots
        return jnp.sum(y @ w)                                                 # 24 columns

    compiled = jax.jit(f).lower(x, w, True).compile()
    counted = matmul_flops(compiled.as_text(), by_width={"24 wide": 24})
    assert counted["total"] == 12 * one + 2 * 64 * 64 * 24
    assert counted["24 wide"] == 2 * 64 * 64 * 24
    assert counted["total_cheapest_branches"] == 10 * one + 2 * 64 * 64 * 24
    xla = compiled.cost_analysis()
    xla = xla[0] if isinstance(xla, list) else xla
    assert xla["flops"] < 0.5 * counted["total"]  # why this module exists


def test_census_counts_each_scope_per_loop_trip():
    x = jnp.ones((64, 64))

    def f(x):
        with jax.named_scope("outside"):
            y = jnp.tanh(x @ x)
        with jax.named_scope("looped"):
            y = jax.lax.fori_loop(0, 7, lambda i, y: jnp.tanh(y @ x) + 1.0, y)
        return y

    counts = census(jax.jit(f).lower(x).compile().as_text(), ["outside", "looped"])
    assert counts["outside"] >= 1
    assert counts["looped"] >= 7 and counts["looped"] % 7 == 0  # the body's per trip
    assert counts["total"] == sum(v for k, v in counts.items() if k != "total")


# A predicate conditional as the GPU backend prints it (``true_computation=``, not
# ``branch_computations={...}``): the trainer's optimised HLO has these.
_PREDICATE_COND = """\
%yes (p: f32[8,8]) -> f32[8,8] {
  %p = f32[8,8]{1,0} parameter(0)
  ROOT %d = f32[8,8]{1,0} dot(%p, %p), lhs_contracting_dims={1}, rhs_contracting_dims={0}
}

%no (q: f32[8,8]) -> f32[8,8] {
  ROOT %q = f32[8,8]{1,0} parameter(0)
}

ENTRY %main (x: f32[8,8], c: pred[]) -> f32[8,8] {
  %x = f32[8,8]{1,0} parameter(0)
  %c = pred[] parameter(1)
  ROOT %r = f32[8,8]{1,0} conditional(%c, %x, %x), true_computation=%yes, false_computation=%no
}
"""


def test_walks_both_forms_of_conditional():
    counted = matmul_flops(_PREDICATE_COND)
    assert counted["total"] == 2 * 8**3
    assert counted["total_cheapest_branches"] == 0
    assert census(_PREDICATE_COND, [])["total"] == 1  # the dot of the costlier branch


def test_loop_census_lists_nested_loops_with_their_trips():
    x = jnp.ones((16, 16))

    def f(x):
        inner = lambda i, y: jnp.tanh(y @ x)  # noqa: E731
        return jax.lax.fori_loop(0, 3, lambda i, y: jax.lax.fori_loop(0, 5, inner, y) + 1.0, x)

    loops = loop_census(jax.jit(f).lower(x).compile().as_text())
    assert [loop["trips"] for loop in loops] == [3, 5]        # outermost first
    assert all(loop["per_trip"] == sum(loop["kinds"].values()) >= 1 for loop in loops)


def test_kernel_kinds_of_gpu_instructions():
    assert kernel_kind('%gemm_fusion_dot.3 = f32[8,8]{1,0} fusion(%a, %b), kind=kCustom') == "gemm"
    assert kernel_kind('%c.1 = (f32[8,8]{1,0}, s8[4]{0}) custom-call(%a, %b), '
                       'custom_call_target="__cublas$gemm"') == "gemm"
    assert kernel_kind('%triton_softmax.2 = f32[8,8]{1,0} fusion(%g), kind=kCustom') == "triton"
    assert kernel_kind('%fusion.338 = f32[536]{0} fusion(%a, %gemm_fusion_dot.34), kind=kCustom, '
                       'backend_config={"fusion_backend_config":{"kind":"__triton"}}') == "triton"
    assert kernel_kind('%gemm_fusion_dot.5 = f32[8,8]{1,0} fusion(%a, %b), kind=kCustom, '
                       'backend_config={"fusion_backend_config":{"kind":"__triton_gemm"}}') \
        == "gemm"
    assert kernel_kind('%input_reduce_fusion = f32[8]{0} fusion(%gemm_fusion_dot.3), '
                       'kind=kInput') == "reduce"  # an operand's name does not decide
    assert kernel_kind('%loop_rsqrt_fusion = f32[8]{0} fusion(%r), kind=kLoop') == "elementwise"
    assert kernel_kind('%copy.4 = f32[8]{0} copy(%r)') == "copy"


def test_matmul_flops_by_scope():
    x = jnp.ones((32, 32))
    one = 2 * 32**3

    def f(x):
        with jax.named_scope("looped"):
            y = jax.lax.fori_loop(0, 4, lambda i, y: jnp.tanh(y @ x), x)
        return jnp.tanh(y @ x)

    counted = matmul_flops(jax.jit(f).lower(x).compile().as_text(), by_scope=["looped"])
    assert counted["scope/looped"] == 4 * one and counted["scope/other"] == one


_UNNAMED = """\
%body (p: f32[8]) -> f32[8] {
  %p = f32[8]{0} parameter(0)
  %a = f32[8]{0} add(%p, %p), metadata={op_name="jit(f)/looped/add"}
  %b = f32[8]{0} multiply(%a, %a), metadata={op_name="jit(f)/looped/mul"}
  ROOT %copy.1 = f32[8]{0} copy(%b)
}

ENTRY %main (x: f32[8]) -> f32[8] {
  %x = f32[8]{0} parameter(0)
  %c = f32[8]{0} add(%x, %x), metadata={op_name="jit(f)/looped/add"}
  %d = f32[8]{0} add(%c, %c), metadata={op_name="jit(f)/outside/add"}
  ROOT %copy.2 = f32[8]{0} copy(%d)
}
"""


def test_unnamed_instructions_take_their_computations_scope_only_where_it_is_clear():
    scopes = instruction_scopes(_UNNAMED, ["looped", "outside"])
    assert scopes["copy.1"] == "looped"   # its computation is all "looped"
    assert scopes["copy.2"] == "other"    # a mixed computation gives no scope
    assert scopes["c"] == "looped" and scopes["d"] == "outside"


# A loop of 4 trips that transposes a 128-element array, then copies two more outside it.
_RELAYOUT_LOOP = """\
%body (t: (s32[], f32[8,16])) -> (s32[], f32[8,16]) {
  %t = (s32[], f32[8,16]{1,0}) parameter(0)
  %i = s32[] get-tuple-element(%t), index=0
  %y = f32[8,16]{1,0} get-tuple-element(%t), index=1
  %tr = f32[8,16]{0,1} transpose(%y), dimensions={0,1}
  %small = f32[2]{0} copy(%i)
  ROOT %out = (s32[], f32[8,16]{1,0}) tuple(%i, %tr)
}

%cond (u: (s32[], f32[8,16])) -> pred[] {
  %u = (s32[], f32[8,16]{1,0}) parameter(0)
  ROOT %p = pred[] constant(true)
}

ENTRY %main (x: f32[8,16]) -> bf16[64] {
  %x = f32[8,16]{1,0} parameter(0)
  %z = s32[] constant(0)
  %init = (s32[], f32[8,16]{1,0}) tuple(%z, %x)
  %w = (s32[], f32[8,16]{1,0}) while(%init), condition=%cond, body=%body, \
backend_config={"known_trip_count":{"n":"4"}}
  %c = f32[8,16]{0,1} copy(%x)
  ROOT %transpose_fusion.2 = bf16[64]{0} fusion(%c), kind=kLoop, calls=%body
}
"""


def test_relayouts_count_loop_trips_and_the_bytes_moved():
    # 4 transposes of 128 f32 in the loop, one copy of 128 f32 and one fusion of 64 bf16
    # after it, each read and written; the 2-element copies only without a floor.
    assert relayouts(_RELAYOUT_LOOP, min_elements=64) == {
        "count": 6, "bytes": 2 * (4 * 128 * 4 + 128 * 4 + 64 * 2)}
    assert relayouts(_RELAYOUT_LOOP)["count"] == 10


def test_kernel_bytes_count_loop_trips_and_only_the_slices_a_loop_reads():
    x = jnp.ones((256, 256))  # 256 KiB
    xs = jnp.ones((8, 256, 256))
    size = 256 * 256 * 4

    def f(xs, y):
        y = jax.lax.fori_loop(0, 10, lambda i, y: jnp.tanh(y * 2.0 + 1.0), y)
        return jax.lax.scan(lambda y, x: (jnp.tanh(y + x), None), y, xs)[0]

    moved = kernel_bytes(jax.jit(f).lower(xs, x).compile().as_text())
    # 10 trips reading and writing y; 8 reading y and one slice of xs (not all of it),
    # writing y; XLA may add a few copies of y around the loops.
    fused = 10 * 2 * size + 8 * 3 * size
    assert fused <= moved["total"] <= fused + 4 * size


# A fusion updating a slice of its buffer in place, and a cuBLAS call with its workspace.
_IN_PLACE = """%fused_update (buffer: f32[64,1024], row: f32[1,1024], i: s32[]) -> f32[64,1024] {
  %buffer = f32[64,1024]{1,0} parameter(0)
  %row = f32[1,1024]{1,0} parameter(1)
  %i = s32[] parameter(2)
  %zero = s32[] constant(0)
  %twice = f32[1,1024]{1,0} add(%row, %row)
  ROOT %dus = f32[64,1024]{1,0} dynamic-update-slice(%buffer, %twice, %i, %zero)
}

ENTRY %main (b: f32[64,1024], r: f32[1,1024], i: s32[], w: f32[1024,1024]) -> f32[64,1024] {
  %b = f32[64,1024]{1,0} parameter(0)
  %r = f32[1,1024]{1,0} parameter(1)
  %i = s32[] parameter(2)
  %w = f32[1024,1024]{1,0} parameter(3)
  %u = f32[64,1024]{1,0} fusion(%b, %r, %i), kind=kLoop, calls=%fused_update
  %g = (f32[64,1024]{1,0}, s8[33554432]{0}) custom-call(%u, %w), \
custom_call_target="__cublas$lt$matmul"
  ROOT %o = f32[64,1024]{1,0} get-tuple-element(%g), index=0
}
"""


def test_kernel_bytes_of_in_place_updates_and_library_calls():
    moved = kernel_bytes(_IN_PLACE)
    update = 1024 * 4 + 1024 * 4 + 4        # the row read, the row written, the index
    gemm = 64 * 1024 * 4 * 2 + 1024 * 1024 * 4  # operands and result, not the workspace
    assert moved == {"total": update + gemm, "kind/elementwise": update, "kind/gemm": gemm}
    by_instruction = kernel_bytes(_IN_PLACE, by_instruction=True)
    assert by_instruction["instruction/u"] == update and by_instruction["instruction/g"] == gemm
    top = costliest_instructions(_IN_PLACE, 1)
    assert [(r["name"], r["bytes"], r["scope"]) for r in top] == [("g", gemm, "other")]
    assert top[0]["type"].startswith("(f32[64,1024]")


# A loop fusion that gathers two rows of an elementwise op over a large vector (only those
# rows are computed, so read), one that reduces inside (each thread reads a whole row), and
# a reduction of one bias sliced out of one agent's row of a stacked parameter vector.
_LOOP_GATHER = """%fused_take (big: f32[4096,256], idx: s32[2,1]) -> f32[2,256] {
  %big = f32[4096,256]{1,0} parameter(0)
  %idx = s32[2,1]{1,0} parameter(1)
  %scale = f32[] constant(0.9)
  %scales = f32[4096,256]{1,0} broadcast(%scale), dimensions={}
  %scaled = f32[4096,256]{1,0} multiply(%big, %scales)
  ROOT %rows = f32[2,256]{1,0} gather(%scaled, %idx), offset_dims={1}, \
collapsed_slice_dims={0}, start_index_map={0}, index_vector_dim=1, slice_sizes={1,256}
}

%add (a: f32[], b: f32[]) -> f32[] {
  %a = f32[] parameter(0)
  %b = f32[] parameter(1)
  ROOT %s = f32[] add(%a, %b)
}

%fused_rowsum (big: f32[4096,256]) -> f32[4096] {
  %big = f32[4096,256]{1,0} parameter(0)
  %zero = f32[] constant(0)
  ROOT %sums = f32[4096]{0} reduce(%big, %zero), dimensions={1}, to_apply=%add
}

%fused_bias_sum (stack: f32[2,65536], k: s32[]) -> f32[] {
  %stack = f32[2,65536]{1,0} parameter(0)
  %k = s32[] parameter(1)
  %zero = s32[] constant(0)
  %agent = f32[1,65536]{1,0} dynamic-slice(%stack, %k, %zero), dynamic_slice_sizes={1,65536}
  %flat = f32[65536]{0} bitcast(%agent)
  %bias = f32[101]{0} slice(%flat), slice={[0:101]}
  %init = f32[] constant(0)
  ROOT %sum = f32[] reduce(%bias, %init), dimensions={0}, to_apply=%add
}

ENTRY %main (x: f32[4096,256], i: s32[2,1], p: f32[2,65536], k: s32[]) -> (f32[2,256], \
f32[4096], f32[]) {
  %x = f32[4096,256]{1,0} parameter(0)
  %i = s32[2,1]{1,0} parameter(1)
  %p = f32[2,65536]{1,0} parameter(2)
  %k = s32[] parameter(3)
  %t = f32[2,256]{1,0} fusion(%x, %i), kind=kLoop, calls=%fused_take
  %r = f32[4096]{0} fusion(%x), kind=kLoop, calls=%fused_rowsum
  %b = f32[] fusion(%p, %k), kind=kInput, calls=%fused_bias_sum
  ROOT %out = (f32[2,256]{1,0}, f32[4096]{0}, f32[]) tuple(%t, %r, %b)
}
"""


def test_kernel_bytes_of_loop_fusions_read_what_their_threads_compute():
    moved = kernel_bytes(_LOOP_GATHER)
    take = 2 * 256 * 4 + 2 * 256 * 4 + 2 * 4   # two rows read and written, two indices
    rowsum = 4096 * 256 * 4 + 4096 * 4         # the reduction reads all of x
    bias = 101 * 4 + 4 + 4  # one agent's bias, down the chain of slices; the index; the sum
    assert moved == {"total": take + rowsum + bias, "kind/elementwise": take + rowsum,
                     "kind/reduce": bias}


# Block-level (Triton) fusions tiled over their output: a LayerNorm-like row computation
# over two stacked members whose root slices one member out reads that member's rows only;
# one that slices the last (row) dimension, one whose reduction mixes the members, one
# that regroups the rows' features before slicing, and the same row slice emitted as a
# plain input fusion read all of their operand.
def _centring(name: str, out: str, stats: str, axes: str, tail: str) -> str:
    """A fused computation that centres ``x (2, 64, 8)`` by sums over ``stats``'s reduced
    axis (``axes``: the broadcast back) and ends in ``tail`` (lines ending in its ROOT)."""
    reduced = "2" if axes == "0,1" else "0"
    return f"""%{name} (x: f32[2,64,8]) -> {out} {{
  %x = f32[2,64,8]{{2,1,0}} parameter(0)
  %zero = f32[] constant(0)
  %sums = {stats} reduce(%x, %zero), dimensions={{{reduced}}}, to_apply=%add
  %means = f32[2,64,8]{{2,1,0}} broadcast(%sums), dimensions={{{axes}}}
  %centred = f32[2,64,8]{{2,1,0}} subtract(%x, %means)
{tail}
}}
"""


_TILED = 'kind=kCustom, backend_config={"fusion_backend_config":{"kind":"__triton",' \
    '"block_level_fusion_config":{}}}'
_ROWS, _MEMBERS = ("f32[2,64]{1,0}", "0,1"), ("f32[64,8]{1,0}", "1,2")
_ROW_SLICES = """%add (a: f32[], b: f32[]) -> f32[] {
  %a = f32[] parameter(0)
  %b = f32[] parameter(1)
  ROOT %s = f32[] add(%a, %b)
}
""" + _centring("centre_member", "f32[1,64,8]", *_ROWS, """\
  ROOT %member = f32[1,64,8]{2,1,0} slice(%centred), slice={[0:1], [0:64], [0:8]}""") \
    + _centring("centre_half_rows", "f32[2,64,4]", *_ROWS, """\
  ROOT %half = f32[2,64,4]{2,1,0} slice(%centred), slice={[0:2], [0:64], [0:4]}""") \
    + _centring("centre_across", "f32[1,64,8]", *_MEMBERS, """\
  ROOT %member = f32[1,64,8]{2,1,0} slice(%centred), slice={[0:1], [0:64], [0:8]}""") \
    + _centring("centre_regrouped", "f32[1,128,4]", *_ROWS, """\
  %halves = f32[2,128,4]{2,1,0} bitcast(%centred)
  ROOT %member = f32[1,128,4]{2,1,0} slice(%halves), slice={[0:1], [0:128], [0:4]}""") \
    + f"""
ENTRY %main (x: f32[2,64,8]) -> (f32[1,64,8], f32[2,64,4], f32[1,64,8], f32[1,64,8], \
f32[1,128,4]) {{
  %x = f32[2,64,8]{{2,1,0}} parameter(0)
  %m = f32[1,64,8]{{2,1,0}} fusion(%x), calls=%centre_member, {_TILED}
  %h = f32[2,64,4]{{2,1,0}} fusion(%x), calls=%centre_half_rows, {_TILED}
  %c = f32[1,64,8]{{2,1,0}} fusion(%x), calls=%centre_across, {_TILED}
  %i = f32[1,64,8]{{2,1,0}} fusion(%x), kind=kInput, calls=%centre_member
  %g = f32[1,128,4]{{2,1,0}} fusion(%x), calls=%centre_regrouped, {_TILED}
  ROOT %out = (f32[1,64,8]{{2,1,0}}, f32[2,64,4]{{2,1,0}}, f32[1,64,8]{{2,1,0}}, \
f32[1,64,8]{{2,1,0}}, f32[1,128,4]{{2,1,0}}) tuple(%m, %h, %c, %i, %g)
}}
"""


def test_kernel_bytes_of_tiled_fusions_that_slice_rows():
    moved = kernel_bytes(_ROW_SLICES, by_instruction=True)
    member, both = 64 * 8 * 4, 2 * 64 * 8 * 4
    assert moved["instruction/m"] == member + member   # one member's rows read and written
    assert moved["instruction/h"] == both + both // 2  # the rows cut: every element read
    assert moved["instruction/c"] == both + member     # the reduction mixes the members
    assert moved["instruction/i"] == both + member     # not tiled over its output
    assert moved["instruction/g"] == both + member     # a view regroups the rows' features


def test_elementwise_ops_count_fused_elements_per_loop_trip():
    """Transcendentals inside fusions, loops and the costliest branch, counted by element:
    5 trips of Mish (exp, log1p, tanh) on 64 × 32 plus a branch's 64 × 32 exponentials."""
    from experiments.bench.hlo import elementwise_ops

    def f(x, flag):
        y = jax.lax.fori_loop(0, 5, lambda i, y: jax.nn.mish(y) + 1.0, x)
        return jax.lax.cond(flag, lambda y: jnp.exp(2.0 * y), lambda y: y - 1.0, y)

    x = jnp.ones((64, 32))
    counted = elementwise_ops(jax.jit(f).lower(x, True).compile().as_text())
    n = 64 * 32
    assert counted["tanh"] == counted["log-plus-one"] == counted["tanh/f32"] == 5 * n, counted
    assert counted["exponential"] == 6 * n, counted   # softplus's 5 trips and the branch
