"""Datasets from the episode log: ``dexmode dataset export`` writes a LeRobotDataset v3.0 (DESIGN §13).

    from services.common.datasets import export_dataset
    result = export_dataset(url, Path("out/dataset"), task="pick_cube")

Modules: ``features`` (the feature specs, fps and hand-source codes), ``parts`` (one episode on its
own: frames, videos, statistics), ``video`` (H.264 encoding and remuxing), ``stats``, ``tables`` (the
parquet files), ``assemble`` (parts -> dataset files), ``export`` (selection, resume, commit, marking),
``cli``. Torch-free; ``pyarrow`` and ``av`` (the ``dataset`` extra) are imported inside functions.
"""

from services.common.datasets.errors import ExportError
from services.common.datasets.export import ExportResult, export_dataset

__all__ = ["ExportError", "ExportResult", "export_dataset"]
