"""Make numba's on-disk cache (``cache=True``) notice edits to *called* code.

numba invalidates a cached function only when its own source file changes.
A dispatcher in ``models/__init__.py`` (or a control law in ``control/``)
that calls ``planar2.regressor`` keeps running the old, inlined
``regressor`` after ``planar2.py`` is edited -- silently (this was observed
here: a flipped sign in ``planar2.regressor_dot`` went unnoticed by the
tests until the cache files were deleted).

``install()`` registers a cache locator for every source file inside the
``elsync_rt`` package tree whose freshness stamp is the file's own stamp
*plus* a digest of the numba-using ``*.py`` files it may depend on: those
of ``elsync_rt/models`` for a function defined in ``models`` (a leaf
package), those of ``elsync_rt/log`` for one in ``log`` (the simulator's
log encoder: it calls no other compiled code and none calls it), those of
the rest of the ``elsync_rt`` tree for any other function (``tests/test_layout.py``
checks that ``models`` imports nothing of the package but ``models`` and this module, and
``log`` nothing but ``log``).
Editing compiled code therefore invalidates the caches that may have
inlined it (a recompile costs seconds), and nothing stale is loaded; edits
to files without numba (CLI, config, logging) invalidate nothing. Cache
files still live where numba puts them (``__pycache__``, or
``NUMBA_CACHE_DIR`` when set). Functions outside the tree are untouched.
``install()`` must run before the ``@njit(cache=True)`` decorators it
should cover execute; ``elsync_rt/__init__.py`` calls it, so importing
any module of the package installs it first. This is the one place that
handles numba's cache.

This uses numba internals (``numba.core.caching``); if they are missing
(another numba version), ``install()`` does nothing and returns False.
"""

import hashlib
import os

_ROOT = os.path.dirname(os.path.abspath(__file__))
_installed = False


_MODELS_DIR = os.path.join(_ROOT, "models")
# compiled code that calls no compiled code of the package outside its folder, and that no compiled
# code outside calls: edits there invalidate its own folder's caches only (the simulator's log encoder)
_SELF_CONTAINED = (os.path.join(_ROOT, "log"),)
_files = {}     # path -> (mtime_ns, size, content sha256 or None if no numba)
_digests = {}   # tuple of per-file entries -> tree digest


def _file_entry(path):
    """(mtime, size, sha256) of a file that mentions numba, else None (memoised)."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    known = _files.get(path)
    if known is not None and known[0] == st.st_mtime_ns and known[1] == st.st_size:
        return known[2]
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError:
        return None
    digest = hashlib.sha256(data).digest() if b"numba" in data else None
    _files[path] = (st.st_mtime_ns, st.st_size, digest)
    return digest


def _tree_digest(root, skip=()):
    """sha256 over (relative path, content) of the *.py files under root that use numba, outside ``skip``.

    Compiled code can only inline other compiled code, so files without
    numba (CLI, config, logging) do not invalidate anything.
    """
    entries = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if d != "__pycache__" and not d.startswith(".")
                             and os.path.join(dirpath, d) not in skip)
        for fn in sorted(filenames):
            if fn.endswith(".py"):
                path = os.path.join(dirpath, fn)
                digest = _file_entry(path)
                if digest is not None:
                    entries.append((os.path.relpath(path, root), digest))
    key = (root, tuple(entries))
    tree = _digests.get(key)
    if tree is None:
        h = hashlib.sha256()
        for rel, digest in entries:
            h.update(rel.encode())
            h.update(b"\0")
            h.update(digest)
        tree = h.hexdigest()
        _digests[key] = tree
    return tree


def _scope(path, root):
    """(tree, folders to skip in it): what a function's compiled code can depend on.

    ``models`` is a leaf (it imports nothing else of the package), so its
    functions depend on ``models`` only and are not invalidated by edits
    elsewhere; a ``_SELF_CONTAINED`` folder's functions depend on that folder
    only and nothing else depends on them; any other function may call into
    the rest of the package.
    """
    for leaf in (_MODELS_DIR, *_SELF_CONTAINED):
        if path.startswith(leaf + os.sep):
            return leaf, ()
    return root, _SELF_CONTAINED


def install(root=_ROOT):
    """Register the tree-aware locator (idempotent). Returns True if active."""
    global _installed
    if _installed:
        return True
    try:
        from numba.core import caching
    except ImportError:  # pragma: no cover
        return False
    impl = getattr(caching, "CacheImpl", None) or getattr(caching, "_CacheImpl", None)
    base_cls = getattr(caching, "_CacheLocator", None)
    if impl is None or base_cls is None or not hasattr(impl, "_locator_classes"):
        return False  # pragma: no cover
    base_locators = tuple(impl._locator_classes)
    root = os.path.abspath(root)

    class PackageTreeLocator(base_cls):
        """numba's usual locator, with a stamp that covers the whole package tree."""

        def __init__(self, inner, scope):
            self._inner = inner
            self._scope = scope

        def get_cache_path(self):
            return self._inner.get_cache_path()

        def get_source_stamp(self):
            return (self._inner.get_source_stamp(), _tree_digest(*self._scope))

        def get_disambiguator(self):
            return self._inner.get_disambiguator()

        @classmethod
        def from_function(cls, py_func, py_file):
            path = os.path.abspath(py_file)
            if not path.startswith(root + os.sep):
                return None
            for loc_cls in base_locators:
                inner = loc_cls.from_function(py_func, py_file)
                if inner is not None:
                    return cls(inner, _scope(path, root))
            return None

    impl._locator_classes.insert(0, PackageTreeLocator)
    _installed = True
    return True


def kernel(fn=None, *, inline: bool = False):
    """``numba.njit(cache=True)`` compiled without reference counting: the allocation-free hot path.

    numba increfs every array of every argument on entry to a function and decrefs it on exit
    (a record of 13 arrays costs 26 atomic operations per call, ~0.3 us); the simulator's tick
    went through ~10 such calls per agent. A kernel skips that. Its rule: it allocates no array and
    returns no array to a caller that counts references (scalars, tuples of scalars or nothing), so
    nothing it hands back is owned. numba refuses to compile an allocation in it (and in the plain
    ``njit`` functions it calls, which inherit the setting).

    ``inline=True`` inlines it into its callers in numba's IR: a call that passes records passes
    every field of every array by value (a law step's four records are ~300 machine words), which
    costs more than many a kernel's arithmetic.
    """
    import numba

    options = dict(cache=True, _nrt=False)
    if inline:
        options["inline"] = "always"
    if fn is None:
        return lambda f: numba.njit(**options)(f)
    return numba.njit(**options)(fn)
