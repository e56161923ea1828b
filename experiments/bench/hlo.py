"""Counting a compiled XLA program from its optimised HLO text, every loop trip included.

XLA's ``cost_analysis()`` counts a ``while`` body once whatever its trip count (a 10-trip
``fori_loop`` of one matmul reports one matmul's FLOPs), so for the update, whose agents and
horizon are ``lax.scan`` loops, it reports less than half of what runs. This walks the text
instead, each instruction weighted by the product of the known trip counts of the loops
around it; fusions are entered, and of a ``conditional`` only the costliest branch counts
(one runs).

- :func:`matmul_flops`: each ``dot`` contributes ``2 · prod(output) · prod(contracted)``;
  ``by_width`` splits the total by the operand widths it names (e.g. the unaligned 1,547-wide
  input). Read the CPU backend's text: a GPU compile turns most dots into cuBLAS custom calls,
  which carry no dot.
- :func:`instruction_scopes` and :func:`census`: the ``jax.named_scope`` each top-level
  instruction comes from (its ``op_name`` metadata), and how many instructions each scope
  executes per call, a compile-time proxy of its kernels (``experiments.bench.attribute``
  counts the real ones in a GPU trace).
- :func:`relayouts`: the copies and transposes one call runs and the bytes they move, where
  the layouts ops want disagree (e.g. a ``vmap``'s batch axis against a batched matmul's).
- :func:`loop_census` and :func:`kernel_kind`: per ``while`` loop of a GPU program, its trip
  count and what one trip launches (GEMMs, Triton fusions, reductions,
  elementwise fusions, copies), the anatomy of an MPPI iteration in docs/PERFORMANCE.md.
- :func:`kernel_bytes`: the device-memory bytes one call's kernels read and write, by kernel
  kind and scope (or instruction); over the measured copy bandwidth, the bytes term of the
  call's time (docs/PERFORMANCE.md, "Bytes"); :func:`costliest_instructions`, the
  instructions that move the most.
- :func:`elementwise_ops`: how many elements each transcendental (or any named) elementwise
  op computes per call, inside fusions too: the arithmetic term of a fused kernel that its
  bytes do not show (Mish's exp, log1p and tanh, docs/PERFORMANCE.md).

    compiled = jax.jit(f).lower(*args).compile()
    matmul_flops(compiled.as_text(), by_width={"1547 wide": 1547})
"""

from __future__ import annotations

import collections
import math
import re
from collections.abc import Callable, Sequence

_SHAPE = re.compile(r"^%?([\w.\-]+) = \w+\[([\d,]*)\]")
_DOT = re.compile(r"= \w+\[([\d,]*)\]\S* dot\(%([\w.\-]+), %([\w.\-]+)\)")
_OP_NAME = re.compile(r'op_name="([^"]*)"')
# Instructions that launch nothing: tuples, views, constants, and the "-done" half of an
# asynchronous pair (its "-start" launches the kernel).
_FREE = re.compile(r" (parameter|get-tuple-element|tuple|bitcast|constant|after-all|[\w-]+-done)\(")

Visit = Callable[[str, dict, int, collections.Counter], None]


def _computations(hlo_text: str) -> tuple[dict[str, list[str]], str]:
    """Instruction lines per computation name, and the entry computation's name."""
    comps: dict[str, list[str]] = {}
    name, entry = None, None
    for line in hlo_text.splitlines():
        if line and not line.startswith(" ") and line.rstrip().endswith("{"):
            head = line.split()
            name = (head[1] if head[0] == "ENTRY" else head[0]).lstrip("%")
            comps[name] = []
            entry = name if head[0] == "ENTRY" else entry
        elif name is not None and line.startswith("  ") and " = " in line:
            comps[name].append(line.strip().removeprefix("ROOT "))
    if entry is None:
        raise ValueError("no ENTRY computation in the HLO text")
    return comps, entry


def _dims(text: str) -> list[int]:
    return [int(d) for d in text.split(",") if d]


def _branches(line: str) -> list[str]:
    """A conditional's branch computations: ``branch_computations={%a, %b, ...}`` (an index
    switch) or ``true_computation=%a, false_computation=%b`` (a predicate, as XLA prints a
    two-way ``lax.cond`` after optimisation)."""
    if m := re.search(r"branch_computations=\{([^}]*)\}", line):
        return [b.strip().lstrip("%") for b in m.group(1).split(",")]
    return re.findall(r"(?:true|false)_computation=%?([\w.\-]+)", line)


def _loop(line: str) -> tuple[str, int | None]:
    """A ``while`` instruction's body computation and its known trip count (None if XLA
    does not know it)."""
    body = re.search(r"body=%?([\w.\-]+)", line).group(1)
    trip = re.search(r'"known_trip_count":\{"n":"(\d+)"', line)
    return body, int(trip.group(1)) if trip else None


def _walk(comps: dict[str, list[str]], name: str, trips: int, visit: Visit,
          total: collections.Counter, pick=max, enter_fusions: bool = True) -> None:
    """Calls ``visit(line, shapes, trips, total)`` for every instruction that runs, loops and
    calls entered (fusions too if ``enter_fusions``); of a conditional, the branch ``pick``
    chooses by its ``total["total"]``."""
    lines = comps[name]
    shapes = {m.group(1): _dims(m.group(2)) for m in map(_SHAPE.match, lines) if m}
    for line in lines:
        if " while(" in line:
            body, trip = _loop(line)
            _walk(comps, body, trips * (trip or 1), visit, total, pick, enter_fusions)
        elif " conditional(" in line:
            costs = []
            for branch in _branches(line):
                costs.append(collections.Counter())
                _walk(comps, branch, trips, visit, costs[-1], pick, enter_fusions)
            total.update(pick(costs, key=lambda c: c["total"]))
        elif " call(" in line or (enter_fusions and " fusion(" in line):
            callee = re.search(r"(?:calls|to_apply)=%?([\w.\-]+)", line).group(1)
            _walk(comps, callee, trips, visit, total, pick, enter_fusions)
        else:
            visit(line, shapes, trips, total)


TRANSCENDENTAL = ("exponential", "exponential-minus-one", "log", "log-plus-one", "tanh",
                  "logistic", "rsqrt", "sqrt", "power", "divide", "sine", "cosine")
"""Elementwise HLO ops that cost a GPU thread many instructions (or a special-function
unit's), unlike an add or a multiply."""


def elementwise_ops(hlo_text: str, ops: Sequence[str] = TRANSCENDENTAL) -> dict[str, int]:
    """``{op: elements}``: how many elements each of ``ops`` computes per call of the
    optimised HLO text, fused or not, every loop trip counted (the costliest branch of a
    conditional), as ``{op}/{dtype}`` too (``tanh/f32``)."""
    comps, entry = _computations(hlo_text)
    pattern = re.compile(r"= (\w+)\[([\d,]*)\]\S* (" + "|".join(map(re.escape, ops)) + r")\(")

    def visit(line: str, shapes: dict, trips: int, total: collections.Counter) -> None:
        if found := pattern.search(line):
            elements = math.prod(_dims(found.group(2))) * trips
            total["total"] += elements   # what a conditional's costliest branch is picked by
            total[found.group(3)] += elements
            total[f"{found.group(3)}/{found.group(1)}"] += elements

    counts: collections.Counter = collections.Counter()
    _walk(comps, entry, 1, visit, counts)
    counts.pop("total", None)
    return dict(counts)


def matmul_flops(hlo_text: str, by_width: dict[str, int] | None = None,
                 by_scope: Sequence[str] = ()) -> dict[str, float]:
    """``{"total": FLOPs, label: FLOPs of the dots with an operand dimension of that width,
    "scope/<name>": FLOPs of the dots traced in that ``jax.named_scope`` (:func:`scope_of`;
    ``scope/other`` outside them), "total_cheapest_branches": FLOPs}`` of the optimised HLO
    text of one compiled program (``compiled.as_text()``). ``total`` and the scopes take every
    conditional's costliest branch, ``total_cheapest_branches`` its cheapest: a branch taken
    on some loop trips only (the update's broadcast, skipped for the last agent) lies between
    the two."""
    comps, entry = _computations(hlo_text)
    widths = dict(by_width or {})
    labels = [*widths, *(f"scope/{s}" for s in (*by_scope, "other") if by_scope)]

    def visit(line: str, shapes: dict, trips: int, total: collections.Counter) -> None:
        if (dot := _DOT.search(line)) is None:
            return
        out, lhs, rhs = _dims(dot.group(1)), shapes[dot.group(2)], shapes[dot.group(3)]
        contracted = _dims(re.search(r"lhs_contracting_dims=\{([\d,]*)\}", line).group(1))
        flops = 2 * math.prod(out) * math.prod(lhs[i] for i in contracted) * trips
        total["total"] += flops
        for label, width in widths.items():
            if width in {*lhs, *rhs, *out}:
                total[label] += flops
        if by_scope:
            m = _OP_NAME.search(line)
            total["scope/" + (scope_of(m.group(1), by_scope) if m else "other")] += flops

    costliest, cheapest = collections.Counter(), collections.Counter()
    _walk(comps, entry, 1, visit, costliest)
    _walk(comps, entry, 1, visit, cheapest, min)
    return {"total": float(costliest["total"]),
            **{label: float(costliest[label]) for label in labels},
            "total_cheapest_branches": float(cheapest["total"])}


def scope_of(op_name: str, scopes: Sequence[str]) -> str:
    """The innermost of ``scopes`` named in an ``op_name`` path (as itself or inside a
    transformation's name, e.g. ``transpose(jvp(model_step))``), else ``"other"``."""
    for part in reversed(op_name.split("/")):
        core = re.sub(r"^(?:[\w]+\()+|\)+$", "", part)
        if core in scopes:
            return core
    return "other"


def _name(line: str) -> str:
    """An instruction line's name, as written, without ``%``."""
    return line.split(" = ")[0].lstrip("%")


def instruction_scopes(hlo_text: str, scopes: Sequence[str]) -> dict[str, str]:
    """Every instruction's name (as written, without ``%``) to its scope (:func:`scope_of`).
    An instruction without ``op_name`` metadata (copies, transposes and concatenations XLA
    inserts) takes the scope of its computation where at least 80% of the named ones have
    that scope (an inserted copy in the MPPI loop's body counts as the loop's), else
    ``"other"``."""
    return _scopes(_computations(hlo_text)[0], scopes)


def _scopes(comps: dict[str, list[str]], scopes: Sequence[str]) -> dict[str, str]:
    out = {}
    for lines in comps.values():
        named = {_name(x): scope_of(m.group(1), scopes)
                 for x in lines if (m := _OP_NAME.search(x))}
        top = collections.Counter(named.values()).most_common(1)
        fallback = top[0][0] if top and top[0][1] >= 0.8 * len(named) else "other"
        out.update({_name(x): named.get(_name(x), fallback) for x in lines})
    return out


def census(hlo_text: str, scopes: Sequence[str]) -> dict[str, int]:
    """Per scope, the top-level instructions (fusions, library calls, copies, sorts; not
    tuples, views or constants) one call executes, every loop trip counted: roughly the
    kernels a GPU launches for it (the backend's fusion decides the exact number)."""
    comps, entry = _computations(hlo_text)
    scope = _scopes(comps, scopes)

    def visit(line: str, shapes: dict, trips: int, total: collections.Counter) -> None:
        if _FREE.search(line):
            return
        total[scope[_name(line)]] += trips
        total["total"] += trips

    counts: collections.Counter = collections.Counter()
    _walk(comps, entry, 1, visit, counts, enter_fusions=False)
    return dict(counts)


_RELAYOUT = re.compile(r" (copy|transpose)\(")
_OUTPUT = re.compile(r" = (\w+)\[([\d,]*)\]")
_ELEMENT_BYTES = {"f64": 8, "s64": 8, "u64": 8, "f32": 4, "s32": 4, "u32": 4, "f16": 2,
                  "bf16": 2, "s16": 2, "u16": 2, "s8": 1, "u8": 1, "pred": 1}


def relayouts(hlo_text: str, min_elements: int = 1) -> dict[str, int]:
    """The top-level copies and transposes one call executes (and fusions named for one),
    every loop trip counted, of outputs with at least ``min_elements`` elements: ``{"count",
    "bytes"}``, the bytes read plus written. Pure data movement: where it grows between two
    variants of one function, the ops around it want layouts that disagree."""
    comps, entry = _computations(hlo_text)

    def visit(line: str, shapes: dict, trips: int, total: collections.Counter) -> None:
        name = _name(line)
        named = " fusion(" in line and ("transpose" in name or "copy" in name)
        out = _OUTPUT.search(line)
        if out is None or not (_RELAYOUT.search(line) or named):
            return
        elements = math.prod(_dims(out.group(2)))
        if elements >= min_elements:
            total["count"] += trips
            total["bytes"] += trips * 2 * elements * _ELEMENT_BYTES.get(out.group(1), 4)

    counts: collections.Counter = collections.Counter()
    _walk(comps, entry, 1, visit, counts, enter_fusions=False)
    return {"count": counts["count"], "bytes": counts["bytes"]}


def kernel_kind(line: str) -> str:
    """What a top-level GPU instruction launches: ``gemm`` (a cuBLAS call or a GEMM fusion),
    ``triton`` (XLA's block-level Triton fusions: row normalisations such as softmax or a
    LayerNorm, and reductions it emits through Triton), ``reduce`` (an input fusion: a
    reduction and what it fused), ``elementwise`` (a loop fusion), ``copy`` or ``other``
    (slices, gathers, sorts, scatters...)."""
    name = _name(line)
    if 'custom_call_target="__cublas' in line or name.startswith("gemm_fusion"):
        return "gemm"
    # By the backend, not the name: the softmax rewriter's fusions are named triton_softmax,
    # but those XLA makes of a two-pass LayerNorm or a reduction keep names like fusion.338.
    if name.startswith("triton_softmax") or '"kind":"__triton"' in line:
        return "triton"
    if "kind=kInput" in line:
        return "reduce"
    if "kind=kLoop" in line:
        return "elementwise"
    if re.search(r" copy(-start)?\(", line):
        return "copy"
    return "other"


def loop_census(hlo_text: str) -> list[dict]:
    """Every ``while`` loop of an optimised (GPU) HLO text: its body, its known trip count
    (None if XLA does not know it) and the instructions one trip launches directly (a nested
    loop's body is listed on its own), by :func:`kernel_kind`; outermost loops first."""
    comps, entry = _computations(hlo_text)
    loops, todo = [], [entry]
    while todo:
        for line in comps[todo.pop(0)]:
            if " while(" not in line:
                continue
            body, trip = _loop(line)
            kinds = collections.Counter(kernel_kind(x) for x in comps[body]
                                        if " while(" not in x and not _FREE.search(x))
            loops.append({"body": body, "trips": trip,
                          "per_trip": sum(kinds.values()), "kinds": dict(kinds)})
            todo.append(body)
    return loops


# ------------------------------------------------------------------ bytes one call moves
_TYPED = re.compile(r"(\w+)\[([\d,]*)\]")
_OPERANDS = re.compile(r"%([\w.\-]+)")
_SLICING = (" dynamic-slice(", " slice(", " gather(")
_VIEWS = (" bitcast(", " reshape(")
_MANY_TO_ONE = (" reduce(", " reduce-window(", " dot(", " convolution(", " sort(",
                " scatter(")


def _type_bytes(type_text: str) -> int:
    """Bytes of an HLO type: ``f32[536,512]{1,0}`` or a tuple of them."""
    return sum(math.prod(_dims(dims)) * _ELEMENT_BYTES.get(kind, 4)
               for kind, dims in _TYPED.findall(type_text) if kind in _ELEMENT_BYTES)


def _output_type(line: str) -> str:
    """The output type of an instruction line: ``f32[...]{...}`` or a whole ``(...)`` tuple."""
    rest = line.split(" = ", 1)[1]
    if not rest.startswith("("):
        return rest.split(" ", 1)[0]
    depth = 0
    for i, char in enumerate(rest):
        depth += {"(": 1, ")": -1}.get(char, 0)
        if depth == 0:
            return rest[: i + 1]
    return rest


def _operands(line: str) -> list[str]:
    """The operand names of an instruction line (its first parenthesised list)."""
    rest = line.split(" = ", 1)[1][len(_output_type(line)):]
    return _OPERANDS.findall(rest[rest.index("("): rest.index(")") + 1])


def _roots(hlo_text: str) -> dict[str, str]:
    """Each computation's ``ROOT`` instruction name."""
    roots, name = {}, None
    for line in hlo_text.splitlines():
        if line and not line.startswith(" ") and line.rstrip().endswith("{"):
            head = line.split()
            name = (head[1] if head[0] == "ENTRY" else head[0]).lstrip("%")
        elif name is not None and line.lstrip().startswith("ROOT "):
            roots[name] = _name(line.strip().removeprefix("ROOT "))
    return roots


def _elements(type_text: str) -> int:
    """Elements of the largest array in an HLO type (one array, or a tuple's largest)."""
    return max((math.prod(_dims(dims)) for _, dims in _TYPED.findall(type_text)), default=0)


_ROW_BREAKING = (" dot(", " convolution(", " sort(", " scatter(", " reduce-window(", " gather(")


def _shape(type_text: str) -> list[int]:
    """The dimensions of an HLO array type (a tuple's first array)."""
    found = _TYPED.search(type_text)
    return _dims(found.group(2)) if found else []


def _rows_sliced(body: list[str], root_line: str, sliced_type: str) -> float | None:
    """For a block-level (Triton) fusion, which XLA tiles over its output: the fraction of
    its computed rows that a ``slice`` root keeps, when the rows are independent (every
    reduction runs over the last dimension, every transpose and view keeps it last and
    whole, nothing contracts or gathers) and the slice keeps the last dimension whole, so
    each tile reads only its own rows of the operands; None otherwise."""
    kept, whole = _shape(_output_type(root_line)), _shape(sliced_type)
    if not kept or kept[-1] != whole[-1] or any(op in x for x in body for op in _ROW_BREAKING):
        return None
    types = {_name(x): _output_type(x) for x in body}
    for x in body:
        ops = _operands(x) if " parameter(" not in x else []
        source = _shape(types.get(ops[0], "")) if ops else []
        if any(op in x for op in _VIEWS) and math.prod(source) == math.prod(whole) and \
                _shape(_output_type(x))[-1:] != source[-1:]:
            return None  # a view of the rows' data that regroups their features (a view of
            #              row statistics may regroup the rows themselves)
        if " reduce(" in x or " transpose(" in x:
            rank = len(source)
            dims = _dims(re.search(r"dimensions=\{([\d,]*)\}", x).group(1))
            if dims[-1:] != [rank - 1] or (" reduce(" in x and len(dims) != 1):
                return None
    return math.prod(kept) / math.prod(whole)


def _fusion_traffic(body: list[str], root: str, operand_types: list[str],
                    output_type: str, loop: bool, tiled: bool = False) -> int:
    """The bytes one fusion reads and writes: each operand in full, except one that the
    fused computation only views and slices (only the slices are read, followed down
    chains: a dynamic-slice of one agent's flat vector, then the slice of one bias), an in-place
    ``dynamic-update-slice`` root (its update is written, the buffer it updates is neither
    read nor written in full), and, in a ``kLoop`` fusion that neither reduces nor
    contracts (one thread per output element), an operand larger than the output: each
    output element reads at most one of its elements (a gather of two Q heads from an
    elementwise Adam step over the whole flat parameter vector computes, and reads, only
    the two heads); and, in a block-level (``tiled``) fusion whose root slices rows of a
    row-local computation, an operand the size of the sliced value: only the kept rows
    (:func:`_rows_sliced`; XLA duplicates a LayerNorm + Mish fusion for each member that a
    stacked network's consumers slice out)."""
    operand_bytes = [_type_bytes(t) for t in operand_types]
    output_bytes = _type_bytes(output_type)
    lines = {_name(x): x for x in body}
    operands = {name: _operands(x) for name, x in lines.items()}  # parsed once per fusion
    params = {int(re.search(r" parameter\((\d+)\)", x).group(1)): _name(x)
              for x in body if " parameter(" in x}
    # One thread per output element that reads one element of each operand, unless the
    # body reduces or contracts (a small reduction can be emitted inside a loop fusion).
    elementwise = loop and not any(op in x for x in body for op in _MANY_TO_ONE)
    users = collections.defaultdict(list)
    for user, ops in operands.items():
        for op in set(ops):
            users[op].append(user)

    def touched(name: str) -> int:
        """The bytes of ``name`` its users read: all of it, unless every user is a view or
        a slice of it (followed down chains such as dynamic-slice, bitcast, slice)."""
        size = _type_bytes(_output_type(lines[name]))
        if name == root or not users[name]:
            return size
        if not all(operands[u][0] == name and any(op in lines[u] for op in _VIEWS + _SLICING)
                   for u in users[name]):
            return size
        return min(size, sum(touched(u) for u in users[name]))

    buffer, threads = None, _elements(output_type)
    if " dynamic-update-slice(" in lines[root]:
        target, update = operands[root][:2]
        output_bytes = _type_bytes(_output_type(lines[update]))
        buffer, threads = target, _elements(_output_type(lines[update]))
    rows, sliced = None, 0
    if tiled and " slice(" in lines[root]:
        sliced_type = _output_type(lines[operands[root][0]])
        rows, sliced = _rows_sliced(body, lines[root], sliced_type), _elements(sliced_type)
    total = output_bytes
    for index, full in enumerate(operand_bytes):
        name = params.get(index)
        if name is None or name == buffer:
            continue
        full = min(full, touched(name))
        elements = _elements(operand_types[index])
        if elementwise and elements:
            full = min(full, threads * (operand_bytes[index] // elements))
        if rows is not None and elements == sliced:
            full = min(full, round(operand_bytes[index] * rows))
        total += full
    return total


def kernel_bytes(hlo_text: str, scopes: Sequence[str] = (),
                 by_instruction: bool = False) -> dict[str, int]:
    """The device-memory bytes one call's kernels read and write, every loop trip counted
    (the costliest branch of a conditional): each top-level instruction reads its operands
    and writes its output, a fusion as one kernel (what it computes inside stays on chip),
    sliced operands and in-place updates counted by the part they touch
    (:func:`_fusion_traffic`), a cuBLAS call without its workspace. Not a floor, which reads
    each input once, but the traffic this compiled program asks for: the bytes term of its
    time. ``{"total", "kind/<kernel_kind>", "scope/<scope>"}`` (scopes as in :func:`census`),
    and with ``by_instruction`` each top-level instruction's share, ``"instruction/<name>"``
    (its name in the text; inside a loop, every trip summed)."""
    comps, entry = _computations(hlo_text)
    roots = _roots(hlo_text)
    types = {_name(x): _output_type(x) for lines in comps.values() for x in lines}
    scope = _scopes(comps, scopes) if scopes else {}

    def visit(line: str, shapes: dict, trips: int, total: collections.Counter) -> None:
        if _FREE.search(line):
            return
        operand_types = [types.get(op, "") for op in _operands(line)]
        reads = [_type_bytes(t) for t in operand_types]
        written = _type_bytes(_output_type(line))
        if 'custom_call_target="__cublas' in line:   # (result, workspace): the result only
            written = _type_bytes(_TYPED.search(_output_type(line)).group(0))
        if " fusion(" in line:
            callee = re.search(r"calls=%?([\w.\-]+)", line).group(1)
            moved = _fusion_traffic(comps[callee], roots[callee], operand_types,
                                    _output_type(line), "kind=kLoop" in line,
                                    kernel_kind(line) == "triton")
        elif " dynamic-slice(" in line:
            moved = 2 * written
        elif " copy-start(" in line:  # (destination, source, context): one copy
            moved = 2 * sum(reads)
        elif " dynamic-update-slice(" in line:
            moved = 2 * _type_bytes(types.get(_operands(line)[1], ""))
        else:
            moved = written + sum(reads)
        total["total"] += trips * moved
        total["kind/" + kernel_kind(line)] += trips * moved
        if scopes:
            total["scope/" + scope.get(_name(line), "other")] += trips * moved
        if by_instruction:
            total["instruction/" + _name(line)] += trips * moved

    counts: collections.Counter = collections.Counter()
    _walk(comps, entry, 1, visit, counts, enter_fusions=False)
    return dict(counts)


def costliest_instructions(hlo_text: str, top: int, scopes: Sequence[str] = ()) -> list[dict]:
    """The ``top`` top-level instructions whose kernels move the most bytes per call
    (:func:`kernel_bytes`, every loop trip summed), costliest first: ``{"name", "bytes",
    "scope", "type", "op_name"}``, the scope as in :func:`instruction_scopes`."""
    moved = kernel_bytes(hlo_text, by_instruction=True)
    named = sorted(((v, k.removeprefix("instruction/")) for k, v in moved.items()
                    if k.startswith("instruction/")), reverse=True)[:top]
    comps = _computations(hlo_text)[0]
    lines = {_name(x): x for body in comps.values() for x in body}
    scope = _scopes(comps, scopes) if scopes else {}
    rows = []
    for size, name in named:
        op_name = _OP_NAME.search(lines[name])
        rows.append({"name": name, "bytes": size, "scope": scope.get(name, "other"),
                     "type": _output_type(lines[name]),
                     "op_name": op_name.group(1) if op_name else ""})
    return rows
