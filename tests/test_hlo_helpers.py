"""tests/_hlo.py's readers of compiled HLO text, on small programs of known structure."""

import itertools

import jax
import jax.numpy as jnp
from jax import lax

from _hlo import container_instructions


def _compiled_text(fn, *args):
    return jax.jit(fn).lower(*args).compile().as_text()


def _opcode(rest):
    """The opcode of an instruction's right-hand side: what follows its type (a tuple type
    is a parenthesised list) up to the operand list."""
    if rest.startswith("("):
        depths = itertools.accumulate((ch == "(") - (ch == ")") for ch in rest)
        rest = rest[next(i for i, d in enumerate(depths) if d == 0) + 1:]
    else:
        rest = rest.split(" ", 1)[1]
    return rest.strip().split("(", 1)[0]


def test_container_instructions_are_the_loops_and_conditionals():
    # one while loop holding one data-dependent conditional; XLA keeps both (a select would
    # replace a conditional whose branches are cheap, so each branch does a product)
    def fn(x, a):
        def body(i, x):
            return lax.cond(jnp.sum(x) > i, lambda x: jnp.tanh(a @ x), lambda x: a.T @ x, x)
        return lax.fori_loop(0, 5, body, x)

    text = _compiled_text(fn, jnp.ones(8), jnp.eye(8))
    names = container_instructions(text)
    # each instruction's opcode, read independently: the word before its operand list
    opcode = {}
    for ln in text.splitlines():
        head = ln.strip().removeprefix("ROOT ").split(" = ", 1)
        if len(head) == 2 and head[0].startswith("%"):
            opcode[head[0][1:]] = _opcode(head[1])
    want = {n for n, op in opcode.items() if op in ("while", "conditional", "call")}
    assert names == want
    kinds = {opcode[n] for n in names}
    assert {"while", "conditional"} <= kinds


def test_a_loop_free_program_has_no_containers():
    text = _compiled_text(lambda x: jnp.tanh(x) @ x, jnp.ones((4, 4)))
    assert container_instructions(text) == frozenset()
