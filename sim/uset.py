"""Iteration order of libstdc++'s std::unordered_set<int> (identity hash, prime rehash policy).

evogym's bounding-box trees are built by iterating such sets (docs/physics.md §2.5), so the contact
summation order of a bit-exact port depends on reproducing it. Written from the described
algorithm: a single forward list; a key whose bucket is empty is linked at the front, a key whose
bucket is already occupied goes just before that bucket's first node; growing the bucket array
re-links every node in list order by the same two rules.
"""
from __future__ import annotations

# libstdc++ prime list, the part reachable by small sets (growth factor 2, next prime above)
_PRIMES = (2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47, 53, 59, 61, 67, 71, 73, 79,
           83, 89, 97, 103, 109, 113, 127, 137, 139, 149, 157, 167, 179, 193, 199, 211, 227, 241,
           257, 277, 293, 313, 337, 359, 383, 409, 439, 467, 503, 541, 577, 619, 661, 709, 761,
           823, 887, 953, 1031, 1109, 1193, 1289, 1381, 1493, 1613, 1741, 1879, 2029, 2179,
           2357, 2549, 2753, 2971, 3209, 3469, 3739, 4027, 4349, 4703, 5087, 5503, 5953, 6427,
           6949, 7517, 8123, 8783, 9497, 10273, 11113, 12011, 12983, 14033, 15173, 16411,
           17749, 19183, 20753, 22447, 24281, 26267, 28411, 30727, 33223, 35933, 38873, 42043)


def _next_bucket_count(n: int) -> int:
    """_Prime_rehash_policy::_M_next_bkt for max_load_factor 1."""
    if n < 14:
        # libstdc++ answers small requests from a fixed table
        return (2, 2, 2, 3, 5, 5, 7, 7, 11, 11, 11, 11, 13, 13)[n] if n > 1 else (1 if n == 0 else 2)
    for p in _PRIMES:
        if p >= n:
            return p
    raise ValueError("set too large for the prime table")


class OrderedIntSet:
    """A set of ints that iterates in libstdc++ unordered_set order."""

    __slots__ = ("_order", "_buckets", "_next_resize")

    def __init__(self):
        self._order: list[int] = []
        self._buckets = 1
        self._next_resize = 0

    def _link(self, order: list[int], key: int, nb: int) -> None:
        b = key % nb
        for i, k in enumerate(order):
            if k % nb == b:
                order.insert(i, key)
                return
        order.insert(0, key)

    def _grow_if_needed(self) -> None:
        n = len(self._order)
        if n + 1 <= self._next_resize:
            return
        need = max(n + 1, 11 if self._next_resize == 0 else 0)
        if need < self._buckets:
            self._next_resize = self._buckets
            return
        nb = _next_bucket_count(max(need + 1, self._buckets * 2))
        old, self._order = self._order, []
        for k in old:
            self._link(self._order, k, nb)
        self._buckets = nb
        self._next_resize = nb

    def add(self, key: int) -> None:
        key = int(key)
        if key in self._order:
            return
        self._grow_if_needed()
        self._link(self._order, key, self._buckets)

    def discard(self, key: int) -> None:
        if key in self._order:
            self._order.remove(key)

    def __iter__(self):
        return iter(list(self._order))

    def __len__(self):
        return len(self._order)

    def __contains__(self, key):
        return key in self._order
