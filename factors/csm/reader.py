"""`read_csm`: the camera model of a usgscsm ISD file, by its ``name_model``."""

from __future__ import annotations

from .frame import FRAME, CSMFrame
from .isd import CSMFormatError, IsdFields, read_isd
from .linescan import LINE_SCANNER, CSMLineScanner
from .state import read_state

__all__ = ["read_csm"]


def read_csm(path):
    """Read a usgscsm ISD (ALE JSON) file or a usgscsm model state (`factors.csm.state`).

    Parameters
    ----------
    path : str or Path
        An ISD (a JSON object with ``name_model``) or a model state (the model name on the
        first line, then JSON: what usgscsm's ``getModelState`` and ASP write).

    Returns
    -------
    CSMLineScanner or CSMFrame

    Raises
    ------
    CSMFormatError
        Naming the file and the field: not JSON, a missing or malformed field, an
        unsupported ``name_model`` or distortion model.
    """
    try:
        with open(path, "rb") as fh:
            head = fh.read(64)
    except OSError as exc:
        raise CSMFormatError(f"{path}: cannot read: {exc.strerror or exc}", str(path)) from None
    # an ISD is a JSON object; a state starts with a model name (a UTF-8 byte-order mark is skipped)
    if head.removeprefix(b"\xef\xbb\xbf").lstrip()[:1] not in (b"{", b""):
        return read_state(path)
    obj, where = read_isd(path)
    fields = IsdFields(obj, where)
    name = fields.raw("name_model")
    models = {LINE_SCANNER: CSMLineScanner, FRAME: CSMFrame}
    if name not in models:
        raise CSMFormatError(f"{where}: `name_model`: {name!r} is not a supported usgscsm model (supported: "
                             f"{', '.join(models)})", where, "name_model")
    return models[name].from_isd(fields)
