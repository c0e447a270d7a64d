"""Ranks of integers by 1-D sorts: the distinct values of an integer array and the distinct rows of an
integer table, each value's or row's rank among them (np.unique's answers, many times faster at a million:
NumPy 2 hashes integers and sorts rows as structured records)."""

import numpy as np


def unique_ints(values, inverse=False):
    """np.unique of a 1-D integer array (sorted distinct values; with ``inverse``, also each value's index
    among them) without NumPy 2's hashing of integers, which is many times slower at a million: a presence
    table over the values' range where it is at most twice their count, else one sort, of each value packed
    with its row into one int64 where both fit (np.sort is several times faster than np.argsort)."""
    values = np.asarray(values).reshape(-1)
    count = len(values)
    low = int(values.min()) if count else 0
    span = int(values.max()) - low + 1 if count else 0
    if span <= 2 * count:
        offset = np.subtract(values, low, dtype=np.int64)
        present = np.zeros(span, dtype=bool)
        present[offset] = True
        distinct = (np.flatnonzero(present) + low).astype(values.dtype, copy=False)
        if not inverse:
            return distinct
        rank = np.cumsum(present, dtype=np.int64)
        rank -= 1
        return distinct, rank[offset]
    if not inverse:
        ordered = np.sort(values)
    else:
        row_bits = (count - 1).bit_length()
        if span - 1 < 1 << (63 - row_bits):
            packed = np.subtract(values, low, dtype=np.int64)
            packed <<= row_bits
            packed |= np.arange(count)
            packed.sort()
            order = packed & ((1 << row_bits) - 1)
            ordered = (packed >> row_bits) + low
            del packed
        else:
            order = np.argsort(values)
            ordered = values[order]
    new = np.empty(len(ordered), dtype=bool)
    new[:1] = True
    np.not_equal(ordered[1:], ordered[:-1], out=new[1:])
    distinct = ordered[new].astype(values.dtype, copy=False)
    if not inverse:
        return distinct
    rank = np.empty(count, dtype=np.int64)
    rank[order] = np.cumsum(new) - 1
    return distinct, rank


def row_ids(rows) -> np.ndarray:
    """(N,) int64 rank of each row of the (N, C) int64 ``rows`` among the distinct rows in lexicographic order:
    ``np.unique(rows, axis=0, return_inverse=True)[1]``, by 1-D sorts. Where runs of equal consecutive rows
    (the faces of one mesh and material, of one grid cell) make at most half the rows, one row per run is
    ranked. Each column becomes an order-keeping code (its offset from its minimum where its span is at most
    N, else its rank among its values); the codes are combined as mixed-radix digits while the key stays below
    2^62, re-ranked where it would not."""
    rows = np.asarray(rows)
    run = None
    if len(rows) > 1:
        new = np.ones(len(rows), dtype=bool)
        np.any(rows[1:] != rows[:-1], axis=1, out=new[1:])
        if np.count_nonzero(new) <= len(rows) // 2:
            run = np.cumsum(new) - 1
            rows = rows[new]
        del new
    ids, size = np.zeros(len(rows), dtype=np.int64), 1
    for column in rows.T:
        if not len(column):
            break
        low = int(column.min())
        span = int(column.max()) - low + 1
        if span <= len(column):
            code = column - low
        else:
            values, code = unique_ints(column, inverse=True)
            span = len(values)
        if size * span >= 1 << 62:
            values, ids = unique_ints(ids, inverse=True)
            size = len(values)
        ids, size = ids * span + code, size * span
    ids = unique_ints(ids, inverse=True)[1]
    return ids if run is None else ids[run]
