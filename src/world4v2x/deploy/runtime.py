"""The exported graphs run by ONNX Runtime behind the PyTorch model's streaming interface.

``OnnxRuntimeModel`` has what ``engine.evaluate.run_stream`` and ``api.StreamingDetector`` use of
a model (``eval``, ``reset``, ``step``, ``decode``, ``parameters``, ``stateful``), so ``eval
--backend onnxruntime`` and ``StreamingDetector(..., backend="onnxruntime")`` stream a split
exactly as with PyTorch: each agent's graph on its own pillars, then the ego graph with the
memory fed back in. The PyTorch model stays beside it for what is not computation: the config,
the byte count of the messages (the communication module's own accounting) and the parameters.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from ..models.outputs import ModelOutput
from .graphs import ExportError, zero_memory
from .onnx_export import default_dir, export_onnx, matches, read_manifest, require_onnx

log = logging.getLogger(__name__)

BACKENDS = ("torch", "onnxruntime")


def send_threshold(cfg) -> float:
    """The threshold a non-ego agent's dense message uses (``model.comm.threshold``, 0: everything)."""
    return float(getattr(cfg.model.comm, "threshold", 0.0))


def agent_feed(pillars, coords, counts, threshold: float, ego: bool) -> dict:
    """The agent graph's inputs for one agent: its pillars ((P, T, 4), (P, 2) iy, ix, (P,)) and
    the threshold of its message (the ego's own map keeps every cell: -1)."""
    return {"pillars": np.ascontiguousarray(pillars, np.float32), "coords": np.ascontiguousarray(coords, np.int64),
            "counts": np.ascontiguousarray(counts, np.int64),
            "send_threshold": np.array([-1.0 if ego else threshold], np.float32)}


def batch_agent_feeds(batch, threshold: float) -> list[dict]:
    """One ``agent_feed`` per agent of a one-sample CoopBatch (its stacked rows), the ego first."""
    pillars, coords, counts = batch.pillars.cpu().numpy(), batch.pillar_coords.cpu().numpy(), batch.pillar_counts.cpu().numpy()
    feeds = []
    for j in range(int(batch.record_len[0])):
        rows = coords[:, 0] == j
        feeds.append(agent_feed(pillars[rows], coords[rows, 1:], counts[rows], threshold, ego=j == 0))
    return feeds


def session(path, threads: int | None = None):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(threads or torch.get_num_threads())
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def find_or_export(checkpoint_file, model, overrides=None, onnx_dir=None) -> tuple[Path, bool]:
    """(the folder of graphs that fit ``checkpoint_file``, whether it is a temporary one):
    ``onnx_dir`` (must fit), else the default folder beside the checkpoint when it fits, else a
    fresh export into a temporary folder."""
    if onnx_dir is not None:
        man = read_manifest(onnx_dir)
        why = matches(man, checkpoint_file, model.top_k)
        if why:
            raise ExportError(f"{Path(onnx_dir) / 'manifest.json'}: {why}; export again with "
                              f"world4v2x export-onnx {checkpoint_file} --out {onnx_dir} --force")
        return Path(onnx_dir), False
    beside = default_dir(checkpoint_file)
    if (beside / "manifest.json").is_file():
        try:
            if matches(read_manifest(beside), checkpoint_file, model.top_k) is None:
                return beside, False
        except ExportError:
            pass
    tmp = Path(tempfile.mkdtemp(prefix="w4v-onnx-"))
    log.info("exporting the ONNX graphs of %s into %s", checkpoint_file, tmp)
    try:
        export_onnx(checkpoint_file, tmp, overrides)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return tmp, True


class OnnxRuntimeModel:
    """Agent and ego graphs in ONNX Runtime, streamed like ``World4V2X.step`` (batch size 1)."""

    def __init__(self, model, cfg, onnx_dir, int8: bool = False, threads: int | None = None):
        require_onnx()
        self.model, self.cfg = model, cfg
        self.onnx_dir = Path(onnx_dir)
        man = read_manifest(onnx_dir)
        agent_file = self.onnx_dir / ("agent.int8.onnx" if int8 else man["graphs"]["agent"]["file"])
        if int8 and not agent_file.is_file():
            raise ExportError(f"{agent_file}: no int8 agent graph here; make it with world4v2x export-onnx CHECKPOINT "
                              f"--out {onnx_dir} --int8 --data DATASET")
        self.int8 = int8
        self.agent = session(agent_file, threads)
        self.ego = session(self.onnx_dir / man["graphs"]["ego"]["file"], threads)
        # without a memory the graph has no use for the ego motion, and the exporter drops it
        self.ego_inputs = {i.name for i in self.ego.get_inputs()}
        self.memory_names = list(man["memory"])
        self.threshold = send_threshold(cfg)
        self.device = torch.device("cpu")
        self._memory = None
        self._key = None

    # the parts of the model interface the streaming code uses
    def eval(self):
        return self

    def parameters(self):
        return self.model.parameters()

    @property
    def stateful(self) -> bool:
        return self.model.stateful

    @property
    def composition(self):
        """The torch model's composition: which agents enter, what they send."""
        return self.model.composition

    def reset(self) -> None:
        self._memory, self._key = None, None

    def agent_message(self, pillars: np.ndarray, coords: np.ndarray, counts: np.ndarray, ego: bool):
        """One agent's graph: its pillars ((P, T, 4), (P, 2) iy, ix, (P,)) -> (x, m) as sent."""
        return self.agent.run(None, agent_feed(pillars, coords, counts, self.threshold, ego))

    @torch.no_grad()
    def step(self, batch) -> ModelOutput:
        if batch.batch_size != 1:
            raise ValueError(f"the ONNX Runtime backend streams one sample per step, got a batch of {batch.batch_size}")
        batch = self.composition.agents(batch)
        batch = batch.to("cpu")
        n = int(batch.record_len[0])
        xs, ms, agent_ms = [], [], []
        for feed in batch_agent_feeds(batch, self.threshold):
            t0 = time.perf_counter()
            x, m = self.agent.run(None, feed)
            agent_ms.append(1000.0 * (time.perf_counter() - t0))
            xs.append(x)
            ms.append(m)
        x, m = np.concatenate(xs), np.concatenate(ms)
        key = (batch.scenario[0], batch.ego_id[0])
        start = self._memory is None or bool(batch.scenario_start[0]) or key != self._key
        if start:
            memory = [t.numpy() for t in zero_memory(self.model, x.shape[-2:])]
            motion = np.eye(4, dtype=np.float32)[None]
        else:
            memory, motion = self._memory, batch.ego_motion.numpy().astype(np.float32)
        feeds = {"x": x, "m": m, "t": batch.pairwise_t[0, :n, 0].numpy().astype(np.float32), "motion": motion}
        feeds.update(zip(self.memory_names, memory))
        feeds = {k: v for k, v in feeds.items() if k in self.ego_inputs}
        t0 = time.perf_counter()
        res = self.ego.run(None, feeds)
        # each graph's own time: a deployment runs the agent graphs on the agents, in parallel
        self.timings = {"agent_ms": agent_ms, "ego_ms": 1000.0 * (time.perf_counter() - t0)}
        boxes, scores = torch.from_numpy(res[0]), torch.from_numpy(res[1])
        self._memory, self._key = res[2:], key
        is_ego = torch.zeros(n, dtype=torch.bool)
        is_ego[0] = True
        per_row = self.model.comm(torch.from_numpy(x), torch.from_numpy(m), is_ego, None).messages
        messages = self.composition.messages(batch, per_row)
        return ModelOutput({}, None, None, None, None, messages, None, None, [(boxes, scores)])

    def decode(self, out: ModelOutput) -> list:
        return out.boxes


def load_backend(backend: str, checkpoint, model, cfg, overrides=None, onnx_dir=None, int8: bool = False):
    """``backend`` "torch" -> the model itself; "onnxruntime" -> an ``OnnxRuntimeModel`` over the
    graphs that fit the checkpoint (``find_or_export``)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend '{backend}': expected one of {', '.join(BACKENDS)}")
    if backend == "torch":
        if int8 or onnx_dir is not None:
            raise ValueError("int8 and an ONNX folder are options of the onnxruntime backend")
        return model
    require_onnx()
    from .graphs import check_exportable

    check_exportable(model, cfg)
    if int8 and onnx_dir is None and not (default_dir(checkpoint) / "agent.int8.onnx").is_file():
        raise ExportError(f"{checkpoint}: no int8 graphs beside it ({default_dir(checkpoint)}); make them with "
                          f"world4v2x export-onnx {checkpoint} --int8 --data DATASET, or pass --onnx DIR")
    folder, temporary = find_or_export(os.fspath(checkpoint), model, overrides, onnx_dir)
    try:
        return OnnxRuntimeModel(model, cfg, folder, int8=int8)
    finally:
        if temporary:  # the sessions hold the graphs: the files exported for this run go
            shutil.rmtree(folder, ignore_errors=True)
