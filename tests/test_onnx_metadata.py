"""What an exported ONNX model says about itself: producer asvnav <version>, model_version
the training step, doc strings on the graph inputs and outputs, torch's version and the
exporter in metadata_props; the shipped models are left as they are."""

from __future__ import annotations

from pathlib import Path

import onnx
import pytest
import torch

from asvnav import __version__
from asvnav.export.metadata import EXPORTER, EXPORTER_KEY, GRAPH_DOCS, TORCH_VERSION_KEY
from asvnav.export.onnx_export import export_model
from asvnav.policies.learned import GRAPH_INPUTS, GRAPH_OUTPUTS, OnnxModel
from asvnav.training.networks import build_network

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("algo", ["iqn", "dqn"])
def test_exported_model_describes_itself(tmp_path: Path, algo: str) -> None:
    torch.manual_seed(0)
    out = tmp_path / f"{algo}.onnx"
    export_model(build_network(algo), algo, out, step=4321, run_id="r1")
    proto = onnx.load(str(out))
    assert (proto.producer_name, proto.producer_version) == ("asvnav", __version__)
    assert proto.model_version == 4321
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta[TORCH_VERSION_KEY].split("+")[0] == torch.__version__.split("+")[0]
    assert meta[EXPORTER_KEY] == EXPORTER
    docs = {v.name: v.doc_string for v in (*proto.graph.input, *proto.graph.output)}
    assert set(docs) == set(GRAPH_INPUTS[algo]) | set(GRAPH_OUTPUTS[algo])
    for name, doc in docs.items():
        assert doc == GRAPH_DOCS[name] and doc.startswith("float32 [B")
    model = OnnxModel.load(out)  # still a valid asvnav model, and its id is its content's
    assert model.model_id == meta["asvnav.model_id"]


def test_unknown_step_gives_model_version_0(tmp_path: Path) -> None:
    torch.manual_seed(0)
    out = tmp_path / "dqn.onnx"
    export_model(build_network("dqn"), "dqn", out)
    assert onnx.load(str(out)).model_version == 0


def test_shipped_models_still_load_with_their_ids() -> None:
    """The shipped files were not re-exported (their ids would change): they keep torch's
    version as producer_version until the next export."""
    for name in ("iqn.onnx", "dqn.onnx", "iqn-int8.onnx"):
        m = OnnxModel.load(ROOT / "models" / name)
        assert m.model_id == m.metadata["asvnav.model_id"]
