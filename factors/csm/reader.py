"""`read_csm`: the camera model of a usgscsm ISD file, by its ``name_model``."""

from __future__ import annotations

from .frame import FRAME, CSMFrame
from .isd import CSMFormatError, IsdFields, read_isd
from .linescan import LINE_SCANNER, CSMLineScanner

__all__ = ["read_csm"]


def read_csm(path):
    """Read a usgscsm ISD (ALE JSON) file.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    CSMLineScanner or CSMFrame

    Raises
    ------
    CSMFormatError
        Naming the file and the field: not JSON, a missing or malformed field, an
        unsupported ``name_model`` or distortion model.
    """
    obj, where = read_isd(path)
    fields = IsdFields(obj, where)
    name = fields.raw("name_model")
    models = {LINE_SCANNER: CSMLineScanner, FRAME: CSMFrame}
    if name not in models:
        raise CSMFormatError(f"{where}: `name_model`: {name!r} is not a supported usgscsm model (supported: "
                             f"{', '.join(models)})", where, "name_model")
    return models[name].from_isd(fields)
