"""Run only the commanded ego head: the exported graph's per-command stacks behind ONNX ``If`` nodes.

PLOP has one 3-FC mixture head per navigation command (4). The PyTorch forward runs all four and
a one-hot of the command picks one (``Einsum("bc,bck...->bk...", onehot, stacked)``): no
data-dependent branch, which training and tracing want. In the deployed graph that means reading
four heads' weights per inference to use one: at the paper preset the float output layers alone
are 4 x 2.2 MB, and the three unused stacks cost 0.75 ms of a 14 ms OpenVINO engine call
(measured, ego-only INT8, 2 AMX cores).

:func:`select_ego_head` rewrites a finished graph (FP32 or quantised) so that, when every row of
the batch carries the same command ``c`` in ``0..3``, only stack ``c`` runs: nested ``If`` nodes on
``command[0] == c``, each branch holding one stack's nodes (weights stay initializers of the main
graph, referenced from the branches). A batch whose rows carry different commands, or a command
outside the known ones, takes the original path (all four stacks and the one-hot) in the last
branch, so the graph's answer is the same for every input: for a command ``c`` the one-hot sum is
``1 * head_c + 0 * head_other`` = ``head_c`` exactly when the other heads are finite, and the
selected branch returns ``head_c`` itself (an Inf or NaN in an unselected head no longer poisons the
answer through ``0 * Inf``).

The pass finds the stacks from the graph itself: the ``Einsum`` nodes whose first input is the
one-hot (a ``Cast`` of ``Equal`` on the ``command`` input) and whose second is a ``Concat`` of one
``Unsqueeze`` per command. The nodes of stack ``c`` are those only its outputs need. A graph without
that structure is returned unchanged (``HeadSelection.applied`` False, with the reason).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import onnx
from onnx import TensorProto, helper


@dataclass
class HeadSelection:
    """What :func:`select_ego_head` did: whether it applied, why not, and how many nodes each branch runs."""

    applied: bool
    reason: str = ""
    commands: int = 0
    nodes_per_head: list[int] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"applied": self.applied, "reason": self.reason, "commands": self.commands,
                "nodes_per_head": self.nodes_per_head}


def _ancestors(starts: list[str], producer: dict[str, onnx.NodeProto], stop: set[str] = frozenset()) -> set[int]:
    """``id()`` of every node the tensors ``starts`` depend on, not looking past the tensors in ``stop``."""
    seen: set[int] = set()
    stack = [s for s in starts if s not in stop]
    while stack:
        node = producer.get(stack.pop())
        if node is None or id(node) in seen:
            continue
        seen.add(id(node))
        stack.extend(i for i in node.input if i and i not in stop)
    return seen


def _find_stacks(graph: onnx.GraphProto, command: str):
    """((Einsum, Concat) pairs that select the commanded stack, number of commands), ""; or None, a reason."""
    producer = {o: n for n in graph.node for o in n.output}
    by_id = {id(n): n for n in graph.node}
    einsums = []
    for node in graph.node:
        if node.op_type != "Einsum" or len(node.input) != 2:
            continue
        onehot, stacked = producer.get(node.input[0]), producer.get(node.input[1])
        if onehot is None or stacked is None or onehot.op_type != "Cast" or stacked.op_type != "Concat":
            continue
        equal = producer.get(onehot.input[0])
        if equal is None or equal.op_type != "Equal":
            continue
        if not any(command in by_id[i].input for i in _ancestors([equal.output[0]], producer)):
            continue
        einsums.append((node, stacked))
    if not einsums:
        return None, "no one-hot command selection (Einsum over a Concat of per-command heads) in the graph"
    counts = {len(c.input) for _, c in einsums}
    onehots = {e.input[0] for e, _ in einsums}
    if len(counts) != 1 or len(onehots) != 1:
        return None, "the command selections disagree on the number of heads or the one-hot"
    for _, concat in einsums:
        if any(producer.get(i) is None or producer[i].op_type != "Unsqueeze" for i in concat.input):
            return None, "a per-command head output is not an Unsqueeze into the stack"
    return (einsums, counts.pop()), ""


def _branch(name: str, nodes: list[onnx.NodeProto], outputs: list[tuple[str, int]], suffix: str) -> onnx.GraphProto:
    """A subgraph running ``nodes`` (copied; the tensors they make renamed with ``suffix``) and returning
    ``outputs`` ((tensor, elem_type) in the original names). Inputs come from the outer scope."""
    made = {o for n in nodes for o in n.output if o}
    rename = {t: t + suffix for t in made}
    body = []
    for node in nodes:
        n = copy.deepcopy(node)
        n.input[:] = [rename.get(i, i) for i in n.input]
        n.output[:] = [rename.get(o, o) for o in n.output]
        if n.name:
            n.name = n.name + suffix
        body.append(n)
    outs = []
    for tensor, elem in outputs:
        inner = rename.get(tensor, tensor)
        if inner == tensor:  # an outer value passed straight through needs a node of the branch's own
            inner = tensor + suffix + "_id"
            body.append(helper.make_node("Identity", [tensor], [inner], name=name + "/identity" + suffix))
        outs.append(helper.make_tensor_value_info(inner, elem, None))
    return helper.make_graph(body, name, [], outs)


def _toposort(nodes: list[onnx.NodeProto], needs: dict[int, set[str]], rank: dict[int, float]) -> list[onnx.NodeProto]:
    """``nodes`` in an order where every node comes after the producers of ``needs[id(node)]``; ties
    broken by ``rank`` (the original order), so an already sorted list comes back as it was."""
    import heapq

    producer = {o: i for i, n in enumerate(nodes) for o in n.output if o}
    deps = [{producer[t] for t in needs[id(n)] if t in producer and producer[t] != i} for i, n in enumerate(nodes)]
    users: list[list[int]] = [[] for _ in nodes]
    for i, d in enumerate(deps):
        for j in d:
            users[j].append(i)
    count = [len(d) for d in deps]
    ready = [(rank[id(n)], i) for i, n in enumerate(nodes) if not count[i]]
    heapq.heapify(ready)
    ordered = []
    while ready:
        _, i = heapq.heappop(ready)
        ordered.append(nodes[i])
        for u in users[i]:
            count[u] -= 1
            if not count[u]:
                heapq.heappush(ready, (rank[id(nodes[u])], u))
    if len(ordered) != len(nodes):
        raise ValueError("the graph has a cycle once the ego heads are selected")
    return ordered


def select_ego_head(model: onnx.ModelProto, command: str = "command") -> tuple[onnx.ModelProto, HeadSelection]:
    """``model`` with the commanded ego stack alone behind ``If`` nodes (see the module docstring).

    Returns (a new model, what was done). The input model is not modified.
    """
    found, reason = _find_stacks(model.graph, command)
    if found is None:
        return model, HeadSelection(False, reason)
    einsums, k = found
    graph = model.graph
    producer = {o: n for n in graph.node for o in n.output}
    order = {id(n): i for i, n in enumerate(graph.node)}
    by_id = {id(n): n for n in graph.node}
    selections = {id(e) for e, _ in einsums} | {id(c) for _, c in einsums}
    # Head c's results before their Unsqueeze into the stacks, one per selection (coef, sigma, logits).
    unsqueezes = [[producer[concat.input[c]] for _, concat in einsums] for c in range(k)]
    head_out = [[u.input[0] for u in row] for row in unsqueezes]
    needed_by = [_ancestors(head_out[c], producer) for c in range(k)]
    # What the rest of the graph computes without looking through the selections (the one-hot included).
    sel_names = [e.output[0] for e, _ in einsums]  # the selected tensors, which the rest of the graph reads
    rest = _ancestors([o.name for o in graph.output] + [e.input[0] for e, _ in einsums], producer,
                      stop=set(sel_names))
    shared = {i for a in range(k) for b in range(a + 1, k) for i in needed_by[a] & needed_by[b]}
    own = [needed_by[c] - shared - rest for c in range(k)]
    if not all(own):
        return model, HeadSelection(False, "the per-command heads share all their nodes; nothing to skip")
    moved = set().union(*own) | selections | {id(u) for row in unsqueezes for u in row}
    made_inside = {o for i in moved for o in by_id[i].output}
    for node in graph.node:  # only the selected tensors may leave the moved nodes
        if id(node) not in moved and any(i in made_inside - set(sel_names) for i in node.input):
            return model, HeadSelection(False, f"node {node.name or node.op_type} outside the heads reads a head's "
                                               "intermediate tensor")
    if any(o.name in made_inside - set(sel_names) for o in graph.output):
        return model, HeadSelection(False, "a graph output is a head's intermediate tensor")

    def ordered(ids: set[int]) -> list[onnx.NodeProto]:
        return [by_id[i] for i in sorted(ids, key=order.__getitem__)]

    elem = TensorProto.FLOAT
    # Nested Ifs, the deepest else first: command c's stack alone when every row asks for c, else the
    # next command, and at the bottom the original path (all stacks and the one-hot).
    tail = _branch("ego_heads_all", ordered(moved), [(n, elem) for n in sel_names], "__all")
    for c in reversed(range(k)):
        then = _branch(f"ego_head_{c}", ordered(own[c]), [(t, elem) for t in head_out[c]], f"__h{c}")
        outs = sel_names if c == 0 else [f"{n}__sel{c}" for n in sel_names]
        node = helper.make_node("If", [f"ego_head_select/is_{c}"], outs, name=f"ego_head_select/if_{c}",
                                then_branch=then, else_branch=tail)
        if c:
            tail = helper.make_graph([node], f"ego_head_select_{c}", [],
                                     [helper.make_tensor_value_info(o, elem, None) for o in outs])
    # Conditions: every row carries the same command, and command[0] == c.
    q = "ego_head_select/"
    scalar = lambda name, v: helper.make_node("Constant", [], [q + name],  # noqa: E731
                                              value=helper.make_tensor(name, TensorProto.INT64, [], [v]))
    pre = [scalar("zero", 0),
           helper.make_node("Gather", [command, q + "zero"], [q + "first"], axis=0),
           helper.make_node("Equal", [command, q + "first"], [q + "same"]),
           helper.make_node("Cast", [q + "same"], [q + "same_i"], to=TensorProto.INT64),
           helper.make_node("ReduceMin", [q + "same_i"], [q + "uniform_i"], keepdims=0),
           helper.make_node("Cast", [q + "uniform_i"], [q + "uniform"], to=TensorProto.BOOL)]
    for c in range(k):
        pre += [scalar(f"c{c}", c),
                helper.make_node("Equal", [q + "first", q + f"c{c}"], [q + f"eq_{c}"]),
                helper.make_node("And", [q + f"eq_{c}", q + "uniform"], [q + f"is_{c}"])]
    for n in pre + [node]:
        n.name = n.name or n.output[0]
    # The selection reads (from the outer scope) every input of the nodes it holds; sort the new node
    # list topologically on that, keeping the original order wherever the dependencies allow.
    reads = {i for m in moved for i in by_id[m].input if i and i not in made_inside}
    kept = [n for n in graph.node if id(n) not in moved]
    first_moved = min(order[m] for m in moved)
    nodes = kept + pre + [node]
    rank = {id(n): (order[id(n)] if id(n) in order else first_moved - 0.5) for n in nodes}
    needs = {id(n): set(n.input) for n in nodes}
    needs[id(node)] |= reads
    out = copy.deepcopy(model)
    del out.graph.node[:]
    out.graph.node.extend(_toposort(nodes, needs, rank))
    kept_names = {o for n in out.graph.node for o in n.output}
    keep_info = [v for v in out.graph.value_info if v.name in kept_names]
    del out.graph.value_info[:]
    out.graph.value_info.extend(keep_info)
    return out, HeadSelection(True, commands=k, nodes_per_head=[len(o) for o in own])


def restore_all_heads(model: onnx.ModelProto) -> onnx.ModelProto:
    """The inverse of :func:`select_ego_head`: ``model`` with its head selection replaced by the path it
    falls back to (all per-command stacks and the one-hot) as plain main-graph nodes, under the tensor
    and node names they had before the selection. A graph without a selection is returned unchanged.

    The per-layer INT8 report needs it: intermediate tensors of ``If`` bodies cannot be graph outputs,
    and the original names are what the float graph's tensors are matched by.
    """
    graph = model.graph
    top = next((n for n in graph.node if n.op_type == "If" and n.name == "ego_head_select/if_0"), None)
    if top is None:
        return model
    branch = top
    while True:  # the deepest else branch holds the original path
        body = next(a.g for a in branch.attribute if a.name == "else_branch")
        nested = [n for n in body.node if n.op_type == "If"]
        if body.name == "ego_heads_all" or not nested:
            break
        branch = nested[0]
    suffix = "__all"

    def original(name: str) -> str:
        return name[: -len(suffix)] if name.endswith(suffix) else name

    restored = []
    for node in body.node:
        n = copy.deepcopy(node)
        n.input[:] = [original(i) for i in n.input]
        n.output[:] = [original(o) for o in n.output]
        n.name = original(n.name)
        restored.append(n)
    out = copy.deepcopy(model)
    nodes = []
    for node in out.graph.node:
        if node.name == top.name:
            nodes.extend(restored)  # the If comes after everything it reads: so do its nodes
        elif not node.name.startswith("ego_head_select/"):
            nodes.append(node)
    del out.graph.node[:]
    out.graph.node.extend(nodes)
    return out
