"""Community Sensor Model cameras from usgscsm image support data (ISD, ALE's JSON).

`read_csm` reads an ISD file of usgscsm's line-scan or frame model and returns the model in
usgscsm's own conventions (body-fixed metres, CSM (line, sample) pixels with (0, 0) the
upper-left image corner, heights as usgscsm defines them). Imports only numpy and scipy.
"""

from .distortion import DISTORTION_MODELS, Distortion
from .frame import FRAME, FRAME_PARAMETER_NAMES, CSMFrame
from .isd import CSMFormatError
from .linescan import LINE_SCANNER, PARAMETER_NAMES, CSMLineScanner
from .reader import read_csm
from .state import model_state, read_state, write_state

__all__ = [
           "DISTORTION_MODELS",
           "FRAME",
           "FRAME_PARAMETER_NAMES",
           "LINE_SCANNER",
           "PARAMETER_NAMES",
           "CSMFormatError",
           "CSMFrame",
           "CSMLineScanner",
           "Distortion",
           "read_csm",
           "read_state",
           "model_state",
           "write_state",
]
