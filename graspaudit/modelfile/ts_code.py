"""What a TorchScript archive's code may do, decided from its source before any of it runs.

A TorchScript archive stores its program as Python-subset source under ``code/`` (one file per
module, ``code/__torch__/pkg/mod.py``). torch compiles it on load and runs ``__setstate__``
methods while loading, so reading the graph after ``torch.jit.load`` is too late. Here the
source is parsed with :mod:`ast` and every method of every class (not only ``forward``) is
held to an allowlist: pure tensor operations, TorchScript's own builtins, and calls of
classes, methods and functions the archive defines. Whatever touches files, shared memory,
processes, threads, the network or the allocator is not on the list.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass, field
from typing import Iterable, Iterator

import torch

#: ``torch.<name>`` / ``ops.aten.<name>``: the operators the built-in architectures use when
#: scripted or traced (convolutions, norms, activations, pooling, resampling), the shape and
#: indexing ops of common exports, and TorchScript's builtins on numbers, lists and strings.
ATEN_OPS = frozenset("""
    conv1d conv2d conv3d _convolution convolution conv_transpose1d conv_transpose2d conv_transpose3d
    batch_norm instance_norm layer_norm group_norm
    relu relu_ relu6 hardtanh hardtanh_ leaky_relu leaky_relu_ elu elu_ selu gelu silu silu_ mish
    sigmoid sigmoid_ tanh tanh_ softplus softmax log_softmax hardswish hardsigmoid prelu threshold
    clamp clamp_ clamp_min clamp_max clip
    dropout dropout_ feature_dropout feature_dropout_ alpha_dropout
    max_pool1d max_pool2d max_pool3d max_pool2d_with_indices avg_pool1d avg_pool2d avg_pool3d
    adaptive_avg_pool1d adaptive_avg_pool2d adaptive_avg_pool3d adaptive_max_pool2d
    upsample_nearest1d upsample_nearest2d upsample_nearest3d upsample_linear1d upsample_bilinear2d
    upsample_bicubic2d upsample_trilinear3d _upsample_nearest_exact1d _upsample_nearest_exact2d
    _upsample_nearest_exact3d _upsample_bilinear2d_aa _upsample_bicubic2d_aa _upsample_lanczos2d_aa
    pixel_shuffle pixel_unshuffle grid_sampler affine_grid_generator
    constant_pad_nd pad reflection_pad1d reflection_pad2d replication_pad1d replication_pad2d
    linear matmul mm bmm addmm einsum
    add add_ sub sub_ rsub mul mul_ div div_ floordiv floor_divide remainder neg pow pow_ sqrt rsqrt
    exp log log1p abs sign sin cos atan2 reciprocal square lerp round floor ceil trunc fmod
    eq ne lt le gt ge __and__ __or__ __xor__ __not__ __is__ __isnot__ __contains__ logical_and
    logical_or logical_not bitwise_not where masked_fill isnan isfinite
    sum mean amax amin max min any all argmax argmin topk sort norm std var prod cumsum
    view view_as reshape reshape_as flatten unflatten permute transpose t contiguous squeeze unsqueeze
    cat stack split split_with_sizes chunk unbind narrow select slice index index_select gather
    expand expand_as repeat flip roll tensor_split __getitem__
    zeros ones full zeros_like ones_like full_like arange linspace tensor scalar_tensor
    to type_as detach clone copy_ fill_ zero_ item numel dim size len format append extend insert
    list str __range_length __derive_index warn device dtype Float Int Bool ScalarImplicit
    IntImplicit FloatImplicit floordiv
""".split())

#: ``ops.prim.<name>`` and graph nodes ``prim::<name>``: TorchScript's control flow and plumbing
PRIM_OPS = frozenset("""
    RaiseException NumToTensor dtype device layout shape is_cuda data min max abs
    Constant GetAttr SetAttr CallMethod CallFunction ListConstruct ListUnpack TupleConstruct
    TupleUnpack TupleIndex DictConstruct If Loop Uninitialized unchecked_cast isinstance Print
    CreateObject NamedTupleConstruct TupleSlice ListIndex Enter Exit Return
""".split())

#: operators refused by name even where a future allowlist might grow (named in the refusal)
DANGEROUS = frozenset("""
    from_file save load _save_for_lite_interpreter share_memory_ _share_filename_ _share_fd_
    pin_memory _pin_memory is_pinned set_ storage untyped_storage _storage _new_with_storage
    as_strided as_strided_ empty empty_like empty_strided resize_ resize_as_ record_stream
    fork wait _fork _wait rpc_async rpc_sync remote awaitable awaitable_wait _pickle _unpickle
""".split())

#: bare names TorchScript source may use besides its own locals and the archive's classes
BUILTIN_NAMES = frozenset("""
    torch ops CONSTANTS annotate unchecked_cast uninitialized isinstance range len int float bool
    str print getattr hasattr enumerate zip min max abs round divmod list dict tuple complex
    Tensor List Tuple Dict Optional Union Any Final NoneType Module ModuleInterface Interface
    NamedTuple Enum Device number __torch__ __annotations__
""".split())

#: names a local variable may not take: it would hide what a reference means
_RESERVED = frozenset({"torch", "ops", "__torch__", "CONSTANTS", "annotate", "getattr", "hasattr", "isinstance"})

#: method definitions that run during unpickling or on save, outside any pass of the model
LOAD_TIME_METHODS = frozenset({"__setstate__", "__getstate__", "__reduce__", "__reduce_ex__", "__del__"})

_ALLOWED_NODES = (
    ast.Module, ast.ClassDef, ast.FunctionDef, ast.arguments, ast.arg, ast.Return, ast.Assign,
    ast.AnnAssign, ast.AugAssign, ast.For, ast.While, ast.If, ast.Expr, ast.Pass, ast.Break,
    ast.Continue, ast.Assert, ast.Call, ast.Attribute, ast.Name, ast.Constant, ast.Subscript,
    ast.Slice, ast.Tuple, ast.List, ast.Dict, ast.BinOp, ast.UnaryOp, ast.BoolOp, ast.Compare,
    ast.IfExp, ast.Load, ast.Store, ast.Del, ast.keyword, ast.operator, ast.unaryop, ast.boolop,
    ast.cmpop, ast.expr_context,
)


@dataclass
class CodeFinding:
    """Why an archive's code is refused: the operation or method, and where it is."""

    what: str
    where: str

    def __str__(self) -> str:
        return f"{self.what} ({self.where})"


@dataclass
class CodeReport:
    """The outcome of reading every code entry: refusals and what was defined."""

    refused: list[CodeFinding] = field(default_factory=list)
    classes: set[str] = field(default_factory=set)
    methods: set[str] = field(default_factory=set)
    ops: set[str] = field(default_factory=set)


def module_name(entry: str) -> str:
    """``code/__torch__/a/b.py`` -> ``__torch__.a.b``."""
    return entry[len("code/"):-len(".py")].replace("/", ".")


def check_sources(sources: dict[str, str]) -> CodeReport:
    """Read every code entry (name relative to the archive root -> text); SyntaxError for
    source that does not parse."""
    trees = {entry: ast.parse(text, filename=entry) for entry, text in sorted(sources.items())}
    report = CodeReport()
    for entry, tree in trees.items():
        prefix = module_name(entry)
        for node in tree.body:
            if isinstance(node, (ast.ClassDef, ast.FunctionDef)):
                report.classes.add(f"{prefix}.{node.name}")
            if isinstance(node, ast.ClassDef):
                report.methods.update(f.name for f in node.body if isinstance(f, ast.FunctionDef))
    for entry, tree in trees.items():
        _Checker(entry, report).check(tree)
    return report


def op_allowed(namespace: str, name: str) -> bool:
    """Whether graph node ``namespace::name`` (or source ``torch.name``) is on the allowlist."""
    if name in DANGEROUS:
        return False
    if namespace == "aten":
        return name in ATEN_OPS
    if namespace == "prim":
        return name in PRIM_OPS
    return False


def refused_node_kinds(kinds: Iterable[str]) -> list[str]:
    """The graph node kinds (``aten::conv2d``) outside the allowlist, for a compiled graph."""
    out = []
    for kind in kinds:
        namespace, _, name = kind.partition("::")
        if not op_allowed(namespace, name.split(".")[0]):
            out.append(kind)
    return sorted(set(out))


def _chain(node: ast.AST) -> str | None:
    parts: list[str] = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if isinstance(node, ast.Name):
        parts.append(node.id)
        return ".".join(reversed(parts))
    return None


class _Checker:
    def __init__(self, entry: str, report: CodeReport):
        self.entry = entry
        self.report = report
        self.where = entry

    def refuse(self, what: str) -> None:
        finding = CodeFinding(what, self.where)
        if finding not in self.report.refused:
            self.report.refused.append(finding)

    def check(self, tree: ast.Module) -> None:
        for node in tree.body:
            if isinstance(node, ast.ClassDef):
                self._class(node)
            elif isinstance(node, ast.FunctionDef):
                self.where = f"{module_name(self.entry)}.{node.name}"
                self._function(node)
            else:
                self.where = self.entry
                self._walk(node, set())

    def _class(self, cls: ast.ClassDef) -> None:
        qual = f"{module_name(self.entry)}.{cls.name}"
        self.where = qual
        if cls.decorator_list or cls.keywords:
            self.refuse("a decorated class")
        for base in cls.bases:
            self._walk(base, set())
        for node in cls.body:
            if isinstance(node, ast.FunctionDef):
                self.where = f"{qual}.{node.name}"
                if node.name in LOAD_TIME_METHODS:
                    self.refuse(f"method {node.name}, which torch runs while loading")
                self._function(node)
            else:
                self.where = qual
                self._walk(node, set())

    def _function(self, fn: ast.FunctionDef) -> None:
        if fn.decorator_list:
            self.refuse("a decorated function")
        local = {a.arg for a in fn.args.posonlyargs + fn.args.args + fn.args.kwonlyargs}
        if fn.args.vararg or fn.args.kwarg:
            self.refuse("*args/**kwargs")
        for node in ast.walk(fn):
            if isinstance(node, ast.Name) and isinstance(node.ctx, (ast.Store, ast.Del)):
                local.add(node.id)
        for shadow in sorted(local & _RESERVED):
            self.refuse(f"a local variable named {shadow}")
        for arg in fn.args.posonlyargs + fn.args.args + fn.args.kwonlyargs:
            if arg.annotation is not None:
                self._walk(arg.annotation, local)
        for default in fn.args.defaults + [d for d in fn.args.kw_defaults if d is not None]:
            self._walk(default, local)
        if fn.returns is not None:
            self._walk(fn.returns, local)
        for stmt in fn.body:
            self._walk(stmt, local)

    def _walk(self, node: ast.AST, local: set[str]) -> None:
        inner: set[int] = set()  # attributes inside a longer chain: only the whole chain is judged
        for sub in _nodes(node):
            if not isinstance(sub, _ALLOWED_NODES):
                self.refuse(f"Python construct {type(sub).__name__}")
                return
            if isinstance(sub, (ast.ClassDef, ast.FunctionDef)):
                self.refuse(f"a nested definition {sub.name}")
                return
            if isinstance(sub, ast.Call):
                self._call(sub, local)
            if isinstance(sub, ast.Attribute):
                inner.add(id(sub.value))
                if isinstance(sub.ctx, ast.Load) and id(sub) not in inner:
                    self._reference(sub, local)
            elif isinstance(sub, ast.Name) and isinstance(sub.ctx, ast.Load):
                if sub.id not in local and sub.id not in BUILTIN_NAMES:
                    self.refuse(f"unknown name {sub.id}")

    def _reference(self, node: ast.Attribute, local: set[str]) -> None:
        chain = _chain(node)
        if chain is None:
            return
        root, _, rest = chain.partition(".")
        if root in local:
            return
        if root == "torch":
            self._op("aten", rest, chain)
        elif root == "ops":
            namespace, _, name = rest.partition(".")
            if name:
                self._op(namespace, name, chain)
        elif root == "__torch__":
            defined = self.report.classes
            if not any(chain == qual or chain.startswith(qual + ".") for qual in defined):
                self.refuse(f"{chain}, which the archive does not define")
        elif root == "CONSTANTS":
            return

    def _op(self, namespace: str, name: str, chain: str) -> None:
        head = name.split(".")[0]
        if "." in name or not op_allowed(namespace, head):
            self.refuse(f"operator {chain}")
        else:
            self.report.ops.add(f"{namespace}::{head}")

    def _call(self, call: ast.Call, local: set[str]) -> None:
        func = call.func
        if isinstance(func, ast.Attribute):
            chain = _chain(func)
            root = chain.split(".")[0] if chain else None
            if root is None or root in local:
                # a method of a module or object the archive defines: (self).trunk(x), (conv1).forward(x);
                # the receiver's type is unknown here, so a name that is also a Tensor method must be
                # an allowed operator too
                name = func.attr
                if name not in self.report.methods:
                    self.refuse(f"method {name}, which no class of the archive defines")
                elif name in LOAD_TIME_METHODS or name in DANGEROUS or (
                        hasattr(torch.Tensor, name) and name not in ATEN_OPS):
                    self.refuse(f"a call of method {name}")
            elif chain == "ops.prim.RaiseException" and len(call.args) > 1:
                if not (isinstance(call.args[1], ast.Constant) and isinstance(call.args[1].value, str)):
                    self.refuse("RaiseException with a computed exception class")
        elif isinstance(func, ast.Name) and func.id in ("getattr", "hasattr"):
            if len(call.args) != 2 or not isinstance(call.args[1], ast.Constant):
                self.refuse(f"{func.id} with a computed attribute name")
            elif str(call.args[1].value).startswith("__"):
                self.refuse(f"{func.id} of {call.args[1].value}")


def _nodes(node: ast.AST) -> Iterator[ast.AST]:
    """``node`` and everything under it, parents first."""
    stack = [node]
    while stack:
        current = stack.pop()
        yield current
        stack.extend(reversed(list(ast.iter_child_nodes(current))))
