"""affviz — look at, compare and correct 3D affordance datasets and models.

Opening a dataset imports neither torch nor viser.
"""
from affviz.core.errors import (AffvizError, ConflictError, FormatError, LabelError, ReadOnlyError,
                                UnknownAffordanceError, UnknownFormatError, UnknownSampleError, WriteError)
from affviz.core.sample import InteractionImage, Mesh, Sample, Task
from affviz.formats import Dataset, open_dataset

__version__ = "0.1.0"

__all__ = [
    "open_dataset", "Dataset", "Sample", "Task", "InteractionImage", "Mesh",
    "AffvizError", "ConflictError", "FormatError", "LabelError", "ReadOnlyError", "UnknownAffordanceError",
    "UnknownFormatError", "UnknownSampleError", "WriteError",
]
