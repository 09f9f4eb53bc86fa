"""The learned cross-view front end: ConvNeXt street and satellite encoders (timm parameter names, plain torch),
their checkpoints, street/satellite pair data sets and training. The stage-1 back end is
:mod:`peng_geo.retrieval.crossview` (``retrieval="crossview"``). torch is imported only when this package is."""
from peng_geo.crossview.checkpoint import (LoadReport, checkpoint_info, convert_backbone, load_backbone, load_model,
                                           read_state, save_model)
from peng_geo.crossview.model import ARCHS, ConvNeXt, CrossViewModel, ModelSpec, infonce_loss
from peng_geo.errors import CrossViewError

__all__ = ["ARCHS", "ConvNeXt", "CrossViewError", "CrossViewModel", "ModelSpec", "infonce_loss", "LoadReport",
           "checkpoint_info", "convert_backbone", "load_backbone", "load_model", "read_state", "save_model"]
