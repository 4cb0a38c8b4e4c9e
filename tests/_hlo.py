"""Compiled-HLO inspection for tests: which LAPACK calls XLA's CPU runtime may run at once.

jaxlib 0.10's batched CPU LAPACK kernels split a vmapped batch over XLA's intra-op pool and
block until the pieces finish; two such calls ready at the same time on a 2-thread pool
deadlock. :func:`lapack_overlaps` lists the pairs of LAPACK calls in one computation with no
data path between them, i.e. the pairs that could be ready together.
"""

import re


def _hlo_computations(text):
    """Parse compiled HLO text: {computation: {instr: (operands, called computations, target)}}."""
    comps, cur = {}, None
    for ln in text.splitlines():
        ln = re.sub(r"/\*.*?\*/", "", ln)
        head = ln.split("{")[0]
        if ln.rstrip().endswith("{") and "=" not in head and "->" in ln:
            cur = re.match(r"^\s*(?:ENTRY\s+)?%?([\w.\-]+)", ln).group(1)
            comps[cur] = {}
            continue
        if ln.strip() == "}":
            cur = None
            continue
        m = re.match(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(.*)$", ln)
        if cur is None or not m:
            continue
        body = m.group(2).split(", metadata")[0]
        # one name per key (a while's "condition=%c, body=%b" are two), a list for branches
        called = [c for _, c in re.findall(r"\b(body|condition|to_apply|calls)=%?([\w.\-]+)", body)]
        for grp in re.findall(r"branch_computations=\{([^}]*)\}", body):
            called += [c.strip().lstrip("%") for c in grp.split(",")]
        tgt = re.search(r'custom_call_target="([^"]+)"', body)
        ops = [o for o in re.findall(r"%([\w.\-]+)", body) if o not in called]
        comps[cur][m.group(1)] = (ops, called, tgt.group(1) if tgt else "")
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


def lapack_loop_depths(text):
    """[(computation, instruction, target, depth)] of every LAPACK custom call, with depth
    the number of while loops around it, counted from the ENTRY computation."""
    comps = _hlo_computations(text)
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
    return [(c, n, t, depth[c]) for c, ins in comps.items() if c in depth
            for n, (_, _, t) in ins.items() if t.startswith("lapack")]
