"""Make numba's on-disk cache (``cache=True``) notice edits to *called* code, and only those.

numba invalidates a cached function only when its own source file changes.
A dispatcher in ``models/__init__.py`` (or a control law in ``control/``)
that calls ``planar2.regressor`` keeps running the old, inlined
``regressor`` after ``planar2.py`` is edited -- silently (this was observed
here: a flipped sign in ``planar2.regressor_dot`` went unnoticed by the
tests until the cache files were deleted).

``install()`` registers a cache locator for every source file of the
``elsync_rt`` and ``devices`` packages whose freshness stamp is

* the file's own code: a digest of its tokens with their positions, comments
  left out (an edited comment on the same lines changes no compiled code;
  a line added or removed does, through the positions), and
* the code it can call: the tokens (comments and positions left out) of the
  *compiled* modules it imports, directly or through other compiled
  modules -- a compiled module uses numba or ``jit.kernel`` -- plus the
  module-level assignments of the other modules those import (constants
  that compiled code freezes).

So an edit to ``control/ch3_adaptive.py`` invalidates the caches of the
modules that import it (the dispatch, the tick, the simulator, the loops),
not those of ``models``, ``net`` or ``log``; an edit to a module without
compiled code (CLI, config, logging) invalidates nothing unless it changes a
module-level assignment a compiled module's file imports. The import graph
is read from the sources (``ast``), once per process. Cache files still live
where numba puts them (``__pycache__``, or ``NUMBA_CACHE_DIR`` when set).
Functions outside the two packages are untouched. ``install()`` must run
before the ``@njit(cache=True)`` decorators it should cover execute;
``elsync_rt/__init__.py`` has it run as soon as numba is imported
(``install_when_numba_loads``), so importing any module of the package
arranges it first, and a process that never imports numba does not pay for
it. This is the one place that handles numba's cache.

This uses numba internals (``numba.core.caching``); if they are missing
(another numba version), ``install()`` does nothing and returns False.
"""

import ast
import hashlib
import importlib.util
import io
import os
import sys
import tokenize

_ROOT = os.path.dirname(os.path.abspath(__file__))
_PACKAGES = (_ROOT, os.path.join(os.path.dirname(_ROOT), "devices"))
#: the package roots with a trailing separator: ``path.startswith(PACKAGE_PREFIXES)`` is a file the stamps cover
PACKAGE_PREFIXES = tuple(p + os.sep for p in _PACKAGES)
_installed = False

_files: dict = {}   # path -> (mtime_ns, size, facts)
_stamps: dict = {}  # path -> the dependency digest of a compiled module (once per process)
_graph = None       # module name -> _Facts


#: base classes whose definitions compiled code depends on (typed records, enums)
_RECORD_BASES = frozenset({"NamedTuple", "namedtuple", "Enum", "IntEnum", "IntFlag", "Flag", "StructRef"})


class _Facts:
    """What the stamp needs of one source file, read once per (mtime, size)."""

    __slots__ = ("data", "_own", "_code", "consts", "imports", "compiled", "deps")

    def __init__(self, data: bytes, mod: str, is_pkg: bool):
        self.data, self._own, self._code = data, None, None
        self.imports, consts, self.compiled = set(), hashlib.sha256(), b"import numba" in data
        try:
            tree = ast.parse(data)
        except SyntaxError:
            tree = ast.Module(body=[], type_ignores=[])
        base = mod.split(".") if is_pkg else mod.split(".")[:-1]
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                self.imports.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    full = ".".join(base[:len(base) - node.level + 1] + ([node.module] if node.module else []))
                else:
                    full = node.module or ""
                self.imports.add(full)
                self.imports.update(f"{full}.{a.name}" for a in node.names)
                if full.startswith("numba") or (full.endswith(".jit") and any(a.name == "kernel" for a in node.names)):
                    self.compiled = True  # numba's decorators, or jit.kernel
        for node in tree.body:  # what compiled code may freeze or type: module-level values, records, enums
            if isinstance(node, (ast.Assign, ast.AnnAssign, ast.AugAssign)) or (
                    isinstance(node, ast.ClassDef) and any(_RECORD_BASES & {n.id for n in ast.walk(b)
                                                                             if isinstance(n, ast.Name)} |
                                                           {n.attr for n in ast.walk(b) if isinstance(n, ast.Attribute)}
                                                           for b in node.bases)):
                consts.update(ast.dump(node).encode())
        self.consts = consts.hexdigest()
        self.deps = None
        if self.compiled:
            self._tokens()
        self.data = None

    def __getstate__(self):
        return {k: getattr(self, k) for k in self.__slots__}

    def __setstate__(self, state):
        for k, v in state.items():
            setattr(self, k, v)

    def _tokens(self):
        own, code = hashlib.sha256(), hashlib.sha256()
        try:
            for tok in tokenize.tokenize(io.BytesIO(self.data).readline):
                if tok.type in (tokenize.COMMENT, tokenize.NL, tokenize.ENCODING):
                    continue
                own.update(f"{tok.type}:{tok.start}:{tok.string}\0".encode())
                code.update(f"{tok.type}:{tok.string}\0".encode())
        except (tokenize.TokenError, SyntaxError):
            own.update(self.data)
            code.update(self.data)
        self._own, self._code = own.hexdigest(), code.hexdigest()

    @property
    def own(self) -> str:
        """Its tokens with their positions, without comments."""
        if self._own is None:
            self._tokens()
        return self._own

    @property
    def code(self) -> str:
        """Its tokens without positions or comments."""
        if self._code is None:
            self._tokens()
        return self._code


def _module_files() -> dict:
    """module name -> path, for the *.py files of the packages."""
    out = {}
    for pkg in _PACKAGES:
        for dirpath, dirnames, filenames in os.walk(pkg):
            dirnames[:] = sorted(d for d in dirnames if d != "__pycache__" and not d.startswith("."))
            rel = os.path.relpath(dirpath, os.path.dirname(pkg)).split(os.sep)
            for fn in filenames:
                if fn.endswith(".py"):
                    parts = rel if fn == "__init__.py" else rel + [fn[:-3]]
                    out[".".join(parts)] = os.path.join(dirpath, fn)
    return out


def _facts_file():
    """Where the facts of the sources are kept between processes (beside numba's cache)."""
    base = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(_ROOT, "__pycache__")
    return os.path.join(base, "elsync-jit-facts.pickle")


def _load_facts() -> None:
    import pickle

    try:
        with open(_facts_file(), "rb") as f:
            known = pickle.load(f)
        if isinstance(known, dict):
            _files.update(known)
    except Exception:  # noqa: BLE001 - none kept, unreadable or of another version: read the sources
        pass


def _save_facts() -> None:
    import pickle
    import tempfile

    path = _facts_file()
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), prefix=".facts-")
        with os.fdopen(fd, "wb") as f:
            pickle.dump({p: (m, n, x) for p, (m, n, x) in _files.items()}, f, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, path)
    except Exception:  # noqa: BLE001 - a read-only tree (or an unpicklable copy): read the sources next time
        pass


def _facts(mod: str, path: str):
    try:
        st = os.stat(path)
        known = _files.get(path)
        if known is not None and known[0] == st.st_mtime_ns and known[1] == st.st_size:
            return known[2]
        with open(path, "rb") as f:
            data = f.read()
    except OSError:
        return None
    facts = _Facts(data, mod, os.path.basename(path) == "__init__.py")
    _files[path] = (st.st_mtime_ns, st.st_size, facts)
    global _dirty
    _dirty = True
    return facts


_dirty = False


def _load_graph() -> dict:
    global _graph
    if _graph is None:
        _load_facts()
        graph = {}
        for mod, path in _module_files().items():
            facts = _facts(mod, path)
            if facts is not None:
                graph[mod] = facts
        for facts in graph.values():  # the imported names that are modules of the packages (and their parents)
            deps = set()
            for name in facts.imports:
                parts = name.split(".")
                deps.update(m for m in (".".join(parts[:i]) for i in range(1, len(parts) + 1)) if m in graph)
            facts.deps = deps
        _graph = graph
        if _dirty:
            _save_facts()
    return _graph


_by_path = None


def _module_of(path: str):
    global _by_path
    if _by_path is None:
        _by_path = {p: m for m, p in _module_files().items()}
    return _by_path.get(path)


def dependencies(mod: str) -> tuple[list, list]:
    """(compiled modules whose code ``mod``'s compiled code can include, other modules whose module-level
    assignments it can freeze): the imports of ``mod`` followed through compiled modules."""
    graph = _load_graph()
    compiled, other, todo = set(), set(), [mod]
    while todo:  # compiled modules through compiled modules
        m = todo.pop()
        for d in graph[m].deps:
            if d == mod or d in compiled:
                continue
            if graph[d].compiled:
                compiled.add(d)
                todo.append(d)
            else:
                other.add(d)
    todo = list(other)
    while todo:  # and the values of the other modules they import, through those (a constant from a constant)
        m = todo.pop()
        for d in graph[m].deps:
            if d != mod and d not in compiled and d not in other:
                other.add(d)
                todo.append(d)
    return sorted(compiled), sorted(other - compiled)


def _stamp(path: str) -> str:
    """The dependency part of a compiled module's stamp (once per process: sources do not change under a
    running process in a way its loaded code could follow)."""
    stamp = _stamps.get(path)
    if stamp is None:
        mod = _module_of(path)
        h = hashlib.sha256()
        if mod is not None:
            graph = _load_graph()
            compiled, other = dependencies(mod)
            for d in compiled:
                h.update(f"{d}:{graph[d].code}\0".encode())
            for d in other:
                h.update(f"{d}=:{graph[d].consts}\0".encode())
        stamp = _stamps[path] = h.hexdigest()
    return stamp


def _own(path: str) -> str:
    _load_graph()
    mod = _module_of(path)
    facts = _facts(mod or "", path)
    return facts.own if facts is not None else ""


def install(root=None):
    """Register the dependency-aware locator (idempotent). Returns True if active."""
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
    roots = tuple(os.path.abspath(r) for r in ((root,) if root else _PACKAGES))

    class PackageTreeLocator(base_cls):
        """numba's usual locator, with a stamp of the file's code and of the compiled code it imports."""

        def __init__(self, inner, path):
            self._inner = inner
            self._path = path

        def get_cache_path(self):
            return self._inner.get_cache_path()

        def get_source_stamp(self):
            return (_own(self._path), _stamp(self._path))

        def get_disambiguator(self):
            return self._inner.get_disambiguator()

        @classmethod
        def from_function(cls, py_func, py_file):
            path = os.path.abspath(py_file)
            if not any(path.startswith(r + os.sep) for r in roots):
                return None
            for loc_cls in base_locators:
                inner = loc_cls.from_function(py_func, py_file)
                if inner is not None:
                    return cls(inner, path)
            return None

    impl._locator_classes.insert(0, PackageTreeLocator)
    _guard_stale_indexes(caching)
    _installed = True
    return True


def install_when_numba_loads() -> None:
    """``install`` now if numba is imported, else right after its import: a process that compiles nothing (the
    log writer's, ``elsync replay``, a command refused for its arguments) does not import numba (~0.4 s of
    CPU on the 2-core VM). numba's decorators come with numba, so none runs before the locator is in."""
    if "numba" in sys.modules:
        install()
    elif not any(isinstance(f, _AfterNumbaImport) for f in sys.meta_path):
        sys.meta_path.insert(0, _AfterNumbaImport())


class _AfterNumbaImport:
    """A ``sys.meta_path`` finder for the top-level ``numba`` only: it finds numba as the other finders do and
    has its loader call ``install`` once numba's ``__init__`` has run; then it takes itself off the path."""

    def find_spec(self, name, path=None, target=None):
        if name != "numba":
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(name)
        loader = getattr(spec, "loader", None)
        if loader is None or not hasattr(loader, "exec_module"):
            return spec  # pragma: no cover - numba as installed is a package of source files
        run_init = loader.exec_module

        def exec_module(module):
            run_init(module)
            install()

        loader.exec_module = exec_module  # this spec's own loader instance (a finder makes one per spec)
        return spec


def _guard_stale_indexes(caching) -> None:
    """An index written by another version of the code may name, in its signatures, a record class (a
    NamedTuple the compiled loop takes) that is gone or renamed: numba unpickles it before it checks the
    stamp, and raises. Such an index is a stale one: read it as empty, so the kernel compiles and the
    index is written anew."""
    import pickle

    index_cls = getattr(caching, "IndexDataCacheFile", None)
    if index_cls is None or getattr(index_cls, "_elsync_stale_guard", False):
        return  # pragma: no cover
    load = index_cls._load_index

    def _load_index(self):
        try:
            return load(self)
        except (AttributeError, ImportError, pickle.UnpicklingError, EOFError, TypeError, ValueError):
            return {}

    index_cls._load_index = _load_index
    index_cls._elsync_stale_guard = True


def kernel(fn=None, *, inline: bool = False, nogil: bool = False):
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
    if nogil:  # it releases the GIL: threads run it on every core
        options["nogil"] = True
    if fn is None:
        return lambda f: numba.njit(**options)(f)
    return numba.njit(**options)(fn)


def cached(dispatcher, literals: dict | None = None) -> bool:
    """Whether numba's on-disk cache holds a current compiled version of ``dispatcher`` (a ``cache=True``
    njit function): its index file exists and its stamp is the sources' (``install``'s locator); with
    ``literals`` ({argument position: value}), a version compiled for those literal values (``specialized``).
    Cheap (one small file read), for saying "compiling ..." before a first call that would compile; False if
    unknown."""
    cache = getattr(dispatcher, "_cache", None)
    index = getattr(getattr(cache, "_cache_file", None), "_load_index", None)
    if index is None:
        return False
    try:
        overloads = index()
        if not literals:
            return bool(overloads)
        from numba.core import types

        want = {i: types.literal(v) for i, v in literals.items()}
        return any(all(len(key[0]) > i and key[0][i] == t for i, t in want.items()) for key in overloads)
    except Exception:  # noqa: BLE001 - an unreadable index is a cold one
        return False


def all_cached(dispatchers) -> bool:
    return all(cached(d) for d in dispatchers)


def specialized(dispatcher, args, literal_positions):
    """The compiled version of ``dispatcher`` for ``args`` with the arguments at ``literal_positions`` typed by
    their value (``numba.literally``): its entry point, to call with the same values.

    A loop that takes the law's id and the model's kind as literals is compiled for that law and model
    alone (``control.dispatch``; numba prunes the other branches of the models' inlined dispatch before
    typing them), so a first run compiles one law and one model, and so does the first run after an edit.
    Called through the dispatcher instead, every call would re-enter numba's typing to find the literal
    version (``Dispatcher._compile_for_args``); the entry point is the compiled function's own wrapper.
    """
    from numba import typeof
    from numba.core import types

    sig = tuple(types.literal(a) if i in literal_positions else typeof(a) for i, a in enumerate(args))
    return dispatcher.compile(sig)
