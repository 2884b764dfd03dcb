"""Connected components of an undirected graph given as edge lists: a compiled
union-find, several times faster than building a sparse matrix for
``scipy.sparse.csgraph.connected_components`` on the scene model's few-thousand-node
grids, with the same labels."""

from __future__ import annotations

import numpy as np

from service.compiled import compiled


def connected_labels(num_nodes: int, ends_a: np.ndarray, ends_b: np.ndarray) -> np.ndarray:
    """(num_nodes,) int64 component label of every node of the undirected graph whose
    edges join ``ends_a[i]`` and ``ends_b[i]``. Labels count 0, 1, ... in the order of
    each component's smallest node (scipy's ``connected_components`` numbering), an
    isolated node being a component of its own."""
    a = np.ascontiguousarray(ends_a, dtype=np.int64).reshape(-1)
    b = np.ascontiguousarray(ends_b, dtype=np.int64).reshape(-1)
    if len(a) != len(b):
        raise ValueError(f"edge ends differ in length: {len(a)} and {len(b)}")
    # The compiled loop does not check its indices.
    if len(a) and (min(a.min(), b.min()) < 0 or max(a.max(), b.max()) >= num_nodes):
        raise ValueError(f"an edge end lies outside the graph's {num_nodes} nodes")
    return _union_find_labels(int(num_nodes), a, b)


@compiled
def _root(parent: np.ndarray, node: int) -> int:
    root = node
    while parent[root] != root:
        root = parent[root]
    while parent[node] != root:  # path compression
        parent[node], node = root, parent[node]
    return root


@compiled
def _union_find_labels(num_nodes: int, ends_a: np.ndarray, ends_b: np.ndarray) -> np.ndarray:
    parent = np.arange(num_nodes)
    for i in range(ends_a.shape[0]):
        ra, rb = _root(parent, ends_a[i]), _root(parent, ends_b[i])
        if ra != rb:
            # The smaller node becomes the root: each component's root is its smallest.
            if ra < rb:
                parent[rb] = ra
            else:
                parent[ra] = rb
    labels = np.empty(num_nodes, dtype=np.int64)
    count = 0
    for node in range(num_nodes):
        root = _root(parent, node)
        if root == node:
            labels[node] = count
            count += 1
        else:
            labels[node] = labels[root]  # root < node: labelled already
    return labels
