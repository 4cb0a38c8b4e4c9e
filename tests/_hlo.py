"""Compiled-HLO inspection for tests: which LAPACK calls XLA's CPU runtime may run at once,
and how deep in while loops an instruction (a LAPACK call, a source file's code) runs.

jaxlib 0.10's batched CPU LAPACK kernels split a vmapped batch over XLA's intra-op pool and
block until the pieces finish; two such calls ready at the same time on a 2-thread pool
deadlock. :func:`lapack_overlaps` lists the pairs of LAPACK calls in one computation with no
data path between them, i.e. the pairs that could be ready together.
"""

import re


def _instructions(text):
    """(computation, instruction, the rest of its line after ``=``) of compiled HLO text."""
    cur = None
    for ln in text.splitlines():
        ln = re.sub(r"/\*.*?\*/", "", ln)
        head = ln.split("{")[0]
        if ln.rstrip().endswith("{") and "=" not in head and "->" in ln:
            cur = re.match(r"^\s*(?:ENTRY\s+)?%?([\w.\-]+)", ln).group(1)
            continue
        if ln.strip() == "}":
            cur = None
            continue
        m = re.match(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(.*)$", ln)
        if cur is not None and m:
            yield cur, m.group(1), m.group(2)


def _hlo_computations(text):
    """Parse compiled HLO text: {computation: {instr: (operands, called computations, target)}}."""
    comps = {}
    for cur, name, rest in _instructions(text):
        body = rest.split(", metadata")[0]
        # one name per key (a while's "condition=%c, body=%b" are two), a list for branches
        called = [c for _, c in re.findall(r"\b(body|condition|to_apply|calls)=%?([\w.\-]+)", body)]
        for grp in re.findall(r"branch_computations=\{([^}]*)\}", body):
            called += [c.strip().lstrip("%") for c in grp.split(",")]
        tgt = re.search(r'custom_call_target="([^"]+)"', body)
        ops = [o for o in re.findall(r"%([\w.\-]+)", body) if o not in called]
        comps.setdefault(cur, {})[name] = (ops, called, tgt.group(1) if tgt else "")
    return comps


def lapack_overlaps(text):
    """Pairs of LAPACK custom calls (or loops/calls containing one) in one computation
    with no data path between them: XLA's CPU runtime may run such a pair at once."""
    comps = _hlo_computations(text)
    memo = {}

    def has_lapack(c):
        if c not in memo:
            memo[c] = False
            memo[c] = any(t.startswith("lapack") or any(has_lapack(x) for x in cl if x in comps)
                          for _, cl, t in comps[c].values())
        return memo[c]

    pairs = []
    for cname, ins in comps.items():
        anc = {}

        def ancestors(n, ins=ins, anc=anc):
            if n not in anc:
                anc[n] = set()
                for o in ins[n][0]:
                    if o in ins:
                        anc[n] |= {o} | ancestors(o)
            return anc[n]

        lap = [n for n, (_, cl, t) in ins.items()
               if t.startswith("lapack") or any(has_lapack(x) for x in cl if x in comps)]
        pairs += [(cname, a, b) for i, a in enumerate(lap) for b in lap[i + 1:]
                  if a not in ancestors(b) and b not in ancestors(a)]
    return pairs


def _loop_depths(comps, text):
    """{computation: the number of while loops around it, counted from ENTRY}."""
    # the computations some while instruction runs (its condition and body)
    loops = {c for ln in text.splitlines() if " while(" in ln
             for c in re.findall(r"\b(?:body|condition)=%?([\w.\-]+)", ln)}
    entry = re.search(r"^ENTRY\s+%?([\w.\-]+)", text, re.M).group(1)
    depth, todo = {entry: 0}, [entry]
    while todo:
        c = todo.pop()
        for _, called, _ in comps[c].values():
            for x in called:
                if x in comps and x not in depth:
                    depth[x] = depth[c] + (1 if x in loops else 0)
                    todo.append(x)
    return depth


def lapack_loop_depths(text):
    """[(computation, instruction, target, depth)] of every LAPACK custom call, with depth
    the number of while loops around it, counted from the ENTRY computation."""
    comps = _hlo_computations(text)
    depth = _loop_depths(comps, text)
    return [(c, n, t, depth[c]) for c, ins in comps.items() if c in depth
            for n, (_, _, t) in ins.items() if t.startswith("lapack")]


def source_frames(text):
    """{stack frame id: [(source file, function, line)] of the frame and every caller frame,
    innermost first} from the compiled HLO's FileNames, FunctionNames, FileLocations and
    StackFrames tables."""
    tables = {k: {} for k in ("FileNames", "FunctionNames", "FileLocations", "StackFrames")}
    sec = None
    for ln in text.splitlines():
        s = ln.strip()
        if s in tables:
            sec = s
            continue
        m = re.match(r"^(\d+) (.*)$", s)
        if sec and m:
            tables[sec][int(m.group(1))] = m.group(2)
        elif not s:
            sec = None

    def field(v, key):
        m = re.search(key + r"=(\d+)", v)
        return int(m.group(1)) if m else 0

    files = {i: v.strip('"') for i, v in tables["FileNames"].items()}
    funcs = {i: v.strip('"') for i, v in tables["FunctionNames"].items()}
    locs = {i: (files[field(v, "file_name_id")], funcs.get(field(v, "function_name_id"), ""),
                field(v, "line")) for i, v in tables["FileLocations"].items()}
    # the table prints a frame's parent one above the parent's own id (0 and 1: none)
    frames = {i: (field(v, "file_location_id"), field(v, "parent_frame_id") - 1)
              for i, v in tables["StackFrames"].items()}
    out = {}
    for i in frames:
        chain, f = [], i
        while f in frames and f not in chain:
            chain.append(f)
            f = frames[f][1]
        out[i] = [locs[frames[c][0]] for c in chain]
    return out


def instruction_frames(text):
    """{(computation, instruction): stack frame id} of the compiled HLO's instructions that
    carry one (see :func:`source_frames` for the frames)."""
    return {(c, n): int(m.group(1)) for c, n, rest in _instructions(text)
            if (m := re.search(r"stack_frame_id=(\d+)", rest))}


def container_instructions(text):
    """Names of the compiled program's while loops, conditionals and calls, whose runtime
    thunks span their whole bodies. By opcode, not by name: XLA names a conditional
    ``cond.N`` as often as ``conditional.N``."""
    op = re.compile(r"(?:^|[\s)}\]])(while|conditional|call)\(")
    return frozenset(name for _, name, rest in _instructions(text)
                     if op.search(rest.split(", metadata")[0]))


def has_source_frames(text):
    """Whether the compiled HLO text carries the stack-frame tables (XLA prints them with
    the instructions' ``stack_frame_id``s)."""
    return re.search(r"^StackFrames$", text, re.M) is not None


def source_loop_depths(text, path_part, function=None):
    """[(computation, instruction, depth)] of every instruction of the compiled HLO whose
    source (its stack frame or a caller's) is in a file whose path contains ``path_part``
    (and, given ``function``, in the function of that name, e.g. ``"_solve.<locals>.refine"``)
    and that depends on data (:func:`_data_dependent`), with depth its number of while loops
    as in :func:`lapack_loop_depths`."""
    comps = _hlo_computations(text)
    depth = _loop_depths(comps, text)
    frames = source_frames(text)
    frame = instruction_frames(text)
    data = _data_dependent(comps, text)
    return [(c, n, depth[c]) for (c, n), fid in frame.items()
            if c in depth and (c, n) in data
            and any(path_part in f and function in (None, fn) for f, fn, _ in frames.get(fid, ()))]


def _data_dependent(comps, text):
    """{(computation, instruction)} that depend on a parameter of their computation (an
    input, a loop's carry, a fusion's operand): not the constants XLA computes once, which
    it moves out of every loop whatever the code."""
    # a parameter's type may be a tuple (a loop's carry), so match up to the opcode
    params = {n for _, n, rest in _instructions(text)
              if re.match(r"^.*?\bparameter\(\d+\)", rest.split(", metadata")[0])}
    out = set()
    for c, ins in comps.items():
        memo = {}

        def dep(n, ins=ins, memo=memo):
            if n not in memo:
                memo[n] = n in params   # (a guard while n's operands are visited)
                memo[n] = n in params or any(dep(o) for o in ins[n][0] if o in ins)
            return memo[n]

        out |= {(c, n) for n in ins if dep(n)}
    return out
