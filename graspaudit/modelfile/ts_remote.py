"""An untrusted TorchScript model run in its sandboxed worker, seen by audits as an nn.Module.

:class:`RemoteModule` is what :class:`graspaudit.models.adapter.GraspModel` holds: its
forward sends the input to the worker and returns the maps. Where the input requires grad
(the scan's trigger reverse-engineering, QFAAP's patch fitting), the pass is a
:class:`torch.autograd.Function` whose backward asks the worker for the vector-Jacobian
product; the worker keeps the graphs of its last few passes for that.

Every pass has a CPU budget: ``Limits.model_cpu_factor`` times the CPU time of the first
(calibration) pass on a blank input, scaled by the batch, at least two seconds and at most
``Limits.model_cpu_s``. A pass that loops ends with a one-line LimitExceeded (exit 3).
"""

from __future__ import annotations

import io
import re
import warnings
from collections import OrderedDict
from typing import Any

import torch
from torch import nn

from graspaudit.errors import BadInputError, UnsafeModelError
from graspaudit.limits import LimitExceeded, current_limits
from graspaudit.modelfile.sandbox import Worker, WorkerDied, died_error
from graspaudit.modelfile.ts_code import refused_node_kinds

FLOOR_CPU_S = 2.0
KEPT_GRAPHS = 4
_PRINTABLE = re.compile(r"[^\x20-\x7e]+")


class ModelRunner:
    """The parent's handle on one worker holding one loaded TorchScript archive."""

    def __init__(self, archive: bytes, name: str):
        self.archive = archive
        self.name = name
        self.calibration_cpu_s: float | None = None
        self.calibration_numel = 1
        self.parameter_shapes: list[list[int]] = []
        self.broken: BadInputError | None = None
        self.next_id = 0
        self.last_layout = "tuple"
        self.worker = self._start()

    # -- worker life ------------------------------------------------------------------------

    def _start(self) -> Worker:
        worker = Worker(_handler(self.archive), prepare=_warm_up)
        ceiling = float(current_limits().model_cpu_s)
        try:
            reply, _ = worker.request({"op": "load", "cpu_s": ceiling}, [], _wall(ceiling))
        except WorkerDied as died:
            raise died_error(self.name, "load", died, ceiling, "model_cpu_s") from None
        if "error" in reply:
            worker.close()
            if reply["error"] == "memory":  # the worker's ceiling, not a damaged file
                raise LimitExceeded(f"loading model {self.name} in its sandboxed worker", "model_memory_bytes")
            raise BadInputError(f"{self.name} is a damaged TorchScript archive (torch cannot load it: "
                                f"{_line(reply.get('message'))})")
        refused = refused_node_kinds(str(k) for k in reply.get("kinds", []))
        if refused:
            worker.close()
            raise UnsafeModelError(f"{self.name}'s compiled graph calls {', '.join(refused[:5])}, which graspaudit "
                                   "does not run", globals_=refused)
        try:
            self.parameter_shapes = [_shape_of(s) for s in reply.get("parameters", [])[:100_000]]
        except (TypeError, ValueError):
            worker.close()
            raise BadInputError(f"{self.name}'s sandboxed worker answered out of protocol",
                                hint="the archive may be hostile") from None
        return worker

    def _worker(self) -> Worker:
        if self.broken is not None:
            raise self.broken
        if self.worker.owner_pid != _pid():
            self.worker = self._start()  # a forked copy of graspaudit gets a worker of its own
        return self.worker

    def close(self) -> None:
        self.worker.close()

    # -- passes -----------------------------------------------------------------------------

    def budget(self, x: torch.Tensor, grad: bool) -> tuple[float, str]:
        """CPU seconds one pass on ``x`` may take, and the limit that set them."""
        limits = current_limits()
        ceiling = float(limits.model_cpu_s)
        if self.calibration_cpu_s is None:
            return ceiling, "model_cpu_s"
        scale = max(x.numel() / self.calibration_numel, 1.0) * (3.0 if grad else 1.0)
        budget = max(FLOOR_CPU_S, self.calibration_cpu_s * limits.model_cpu_factor * scale)
        return (ceiling, "model_cpu_s") if budget >= ceiling else (budget, "model_cpu_factor")

    def run(self, x: torch.Tensor, grad: bool, training: bool = False) -> tuple[list[torch.Tensor], str, int]:
        """The model's outputs on ``x``, their layout ("tensor" or "tuple") and the pass id."""
        cpu_s, limit = self.budget(x, grad)
        self.next_id += 1
        header = {"op": "forward", "id": self.next_id, "grad": grad, "training": training, "cpu_s": cpu_s}
        reply, outs = self._request(header, [x.detach()], cpu_s, limit, f"forward pass on a {_shape(x)} input")
        if self.calibration_cpu_s is None:
            cpu_s = reply.get("cpu_s")
            self.calibration_cpu_s = max(float(cpu_s), 1e-3) if isinstance(cpu_s, (int, float)) else 1e-3
            self.calibration_numel = max(x.numel(), 1)
        layout = reply.get("layout")
        if layout not in ("tensor", "tuple") or (layout == "tensor" and len(outs) != 1):
            raise BadInputError(f"model {self.name} returned {_line(reply.get('returned', 'something else'))}, "
                                "not tensors", hint="a grasp model returns four maps or one N×4×H×W tensor")
        if any(not o.is_floating_point() for o in outs):
            raise BadInputError(f"model {self.name} returned maps that are not floating point")
        return outs, layout, self.next_id

    def vjp(self, pass_id: int, x: torch.Tensor, grads: tuple[torch.Tensor, ...]) -> torch.Tensor:
        """The gradient of the outputs of pass ``pass_id`` weighted by ``grads``, with respect to its input."""
        cpu_s, limit = self.budget(x, grad=True)
        header = {"op": "backward", "id": pass_id, "cpu_s": cpu_s}
        _, out = self._request(header, [g.detach() for g in grads], cpu_s, limit, "backward pass")
        if len(out) != 1 or tuple(out[0].shape) != tuple(x.shape):
            raise BadInputError(f"model {self.name}'s worker returned a gradient of the wrong shape")
        return out[0].to(x.dtype)

    def _request(self, header: dict[str, Any], tensors: list[torch.Tensor], cpu_s: float, limit: str,
                 what: str) -> tuple[dict[str, Any], list[torch.Tensor]]:
        worker = self._worker()
        try:
            reply, outs = worker.request(header, tensors, _wall(cpu_s))
        except WorkerDied as died:
            self.broken = died_error(self.name, what, died, cpu_s, limit)
            raise self.broken from None
        error = reply.get("error")
        if error == "memory":
            raise LimitExceeded(f"model {self.name}'s {what}", "model_memory_bytes")
        if error:
            raise ModelPassError(_line(reply.get("message")))
        return reply, outs


class ModelPassError(BadInputError):
    """The model raised an error in its worker (its message, one line)."""


class RemoteModule(nn.Module):
    """The parent's stand-in for a TorchScript module that runs in a sandboxed worker.

    Its parameters have the shapes of the model's but live on the meta device (they are
    counted, never computed with): the weights stay in the worker.
    """

    def __init__(self, runner: ModelRunner):
        super().__init__()
        self.runner = runner
        self.weights = nn.ParameterList(nn.Parameter(torch.empty(s, device="meta"), requires_grad=False)
                                        for s in runner.parameter_shapes)

    def forward(self, x: torch.Tensor) -> Any:
        if torch.is_grad_enabled() and x.requires_grad:
            outs = _RemotePass.apply(self.runner, self.training, x)
            layout = self.runner.last_layout
        else:
            outs, layout, _ = self.runner.run(x, grad=False, training=self.training)
        return outs[0] if layout == "tensor" else tuple(outs)

    def _apply(self, fn: Any, recurse: bool = True) -> "RemoteModule":
        return self  # .to(), .float(), channels_last: the worker's module keeps its own


class _RemotePass(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, runner: ModelRunner, training: bool, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        outs, layout, pass_id = runner.run(x, grad=True, training=training)
        runner.last_layout = layout
        ctx.runner, ctx.pass_id = runner, pass_id
        ctx.save_for_backward(x)
        return tuple(outs)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, *grads: torch.Tensor) -> tuple[None, None, torch.Tensor]:
        (x,) = ctx.saved_tensors
        return None, None, ctx.runner.vjp(ctx.pass_id, x, grads)


# -- what runs in the worker --------------------------------------------------------------------


def _handler(archive: bytes):
    """The worker's request handler; ``archive`` (checked, rebuilt) is loaded after confinement."""
    state: dict[str, Any] = {"module": None, "graphs": OrderedDict()}

    def handle(header: dict[str, Any], tensors: list[torch.Tensor]) -> tuple[dict[str, Any], list[torch.Tensor]]:
        op = header.get("op")
        if op == "load":
            return _load(state, archive), []
        module = state["module"]
        if module is None:
            raise RuntimeError("no model loaded")
        if op == "forward":
            return _forward(state, module, header, tensors[0])
        if op == "backward":
            entry = state["graphs"].get(header.get("id"))
            if entry is None:
                raise RuntimeError("the graph of that pass is no longer kept")
            x, outs = entry
            pairs = [(o, g.to(o.dtype)) for o, g in zip(outs, tensors) if o.requires_grad]
            if not pairs:
                return {}, [torch.zeros_like(x)]
            # one scalar, so autograd need not import its symbolic-shape checks (seconds, and read
            # from files the sandbox no longer allows)
            weighted = sum((o * g).sum() for o, g in pairs)
            (gx,) = torch.autograd.grad([weighted], [x], retain_graph=True, allow_unused=True)
            return {}, [torch.zeros_like(x) if gx is None else gx]
        raise RuntimeError(f"unknown request {op!r}")

    return handle


def _warm_up() -> None:
    """Before confinement: let torch import what a forward and backward pass import lazily."""
    x = torch.rand(1, 2, 8, 8, requires_grad=True)
    w = torch.rand(2, 2, 3, 3)
    y = torch.nn.functional.interpolate(torch.relu(torch.nn.functional.conv2d(x, w, padding=1)), scale_factor=2.0)
    torch.autograd.grad([y.sum()], [x])


def _load(state: dict[str, Any], archive: bytes) -> dict[str, Any]:
    import time

    torch._C._set_graph_executor_optimize(False)  # the same interpreter path every pass: steady CPU times
    start = time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        module = torch.jit.load(io.BytesIO(archive), map_location="cpu")
    module.eval()
    state["module"] = module
    kinds: set[str] = set()
    for sub in module.modules():
        for name in sub._c._method_names():
            _collect_kinds(sub._c._get_method(name).graph, kinds)
    return {"parameters": [list(p.shape) for p in module.parameters()], "kinds": sorted(kinds),
            "cpu_s": time.process_time() - start}


def _collect_kinds(graph: Any, kinds: set[str]) -> None:
    stack = list(graph.nodes())
    while stack:
        node = stack.pop()
        kinds.add(node.kind())
        for block in node.blocks():
            stack.extend(block.nodes())


def _forward(state: dict[str, Any], module: Any, header: dict[str, Any], x: torch.Tensor
             ) -> tuple[dict[str, Any], list[torch.Tensor]]:
    import time

    training = bool(header.get("training"))
    if module.training != training:
        module.train(training)
    grad = bool(header.get("grad"))
    start = time.process_time()
    if grad:
        x = x.clone().requires_grad_(True)
        with torch.enable_grad():
            out = module(x)
    else:
        with torch.inference_mode():
            out = module(x)
    cpu_s = time.process_time() - start
    if isinstance(out, torch.Tensor):
        layout, outs = "tensor", [out]
    elif isinstance(out, (tuple, list)) and all(isinstance(o, torch.Tensor) for o in out):
        layout, outs = "tuple", list(out)
    else:
        return {"layout": "other", "returned": type(out).__name__, "cpu_s": cpu_s}, []
    if grad:
        graphs = state["graphs"]
        graphs[header.get("id")] = (x, outs)
        while len(graphs) > KEPT_GRAPHS:
            graphs.popitem(last=False)
    return {"layout": layout, "cpu_s": cpu_s}, [o.detach() for o in outs]


# -- helpers ----------------------------------------------------------------------------------------


def _wall(cpu_s: float) -> float:
    """Wall-clock seconds to wait for a pass of ``cpu_s`` CPU seconds on a busy machine."""
    return 4.0 * cpu_s + 10.0


def _line(text: Any) -> str:
    """A worker's message as one short printable line (it comes from untrusted code)."""
    from graspaudit.modelfile import torch_error_line

    line = torch_error_line(RuntimeError(str(text or "")))
    return _PRINTABLE.sub(" ", line).strip()[:240] or "no message"


def _shape_of(value: Any) -> list[int]:
    """A parameter shape as the worker reported it, checked (it comes from untrusted code)."""
    if not isinstance(value, list) or len(value) > 8 or not all(isinstance(n, int) and 0 <= n < 1 << 40
                                                                 for n in value):
        raise ValueError("not a shape")
    return list(value)


def _shape(x: torch.Tensor) -> str:
    return "x".join(str(n) for n in x.shape)


def _pid() -> int:
    import os

    return os.getpid()
