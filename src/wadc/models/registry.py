"""The device models wadc knows, by the name used in case files, and the fixed kernel order.

Kernel tables run in ``TABLES`` order in every evaluation: machines publish speed, power and terminal
quantities; stabilisers read them; exciters and governors read stabiliser outputs; loads last.
"""

from __future__ import annotations

from wadc.models.base import ModelType
from wadc.models.exciters import DC1A, ESDC2A, ESST3A, ESST4B, EXAC1, EXAC4, EXDC2, EXST1, IEEET1, IEEEX1, ST1A
from wadc.models.governors import IEEEG1, IEESGO, TGOV1, TGREHEAT
from wadc.models.loads import ZIPLOAD
from wadc.models.machines import GENCLS, GENROU
from wadc.models.pss import IEEEST, ST2CUT
from wadc.models.wind import DFIG

GENROU.table = "GENROU"
GENCLS.table = "GENCLS"

#: table name -> the model class whose kernels serve it
TABLES: dict[str, type[ModelType]] = {
    "GENROU": GENROU,
    "GENCLS": GENCLS,
    "IEEEST": IEEEST,
    "DCEXC": DC1A,
    "ST1A": ST1A,
    "TGOV1": TGOV1,
    "TGREHEAT": TGREHEAT,
    "ZIPLOAD": ZIPLOAD,
    "DFIG": DFIG,
    "IEEEG1": IEEEG1,     # last in wadc.sim.dae.TABLE_ORDER too: their outputs are read only by derivatives
    "EXAC1": EXAC1,
    "ESST3A": ESST3A,
    "IEESGO": IEESGO,
    "ESST4B": ESST4B,
    "ST2CUT": ST2CUT,     # its output is evaluated with IEEEST's, before the exciters that read it
}

#: model name in a case file -> model class, by role
MODELS: dict[str, dict[str, type[ModelType]]] = {
    "machine": {"GENROU": GENROU, "GENCLS": GENCLS},
    "exciter": {"DC1A": DC1A, "ESDC1A": DC1A, "IEEEX1": IEEEX1, "EXDC2": EXDC2, "ST1A": ST1A, "EXST1": EXST1,
                "IEEET1": IEEET1, "ESDC2A": ESDC2A, "EXAC1": EXAC1,
                "ESST3A": ESST3A, "EXAC4": EXAC4, "ESST4B": ESST4B},
    "pss": {"IEEEST": IEEEST, "ST2CUT": ST2CUT},
    # TGOV1N (ANDES): pref and paux summed after the droop gain, which is how wadc's TGOV1 is written
    "governor": {"TGOV1": TGOV1, "TGOV1N": TGOV1, "TGREHEAT": TGREHEAT, "IEEEG1": IEEEG1,
                 "IEESGO": IEESGO},
    "wind": {"DFIG": DFIG},
}


def lookup(role: str, table: dict, where: str) -> tuple[type[ModelType] | None, list[str]]:
    """The model class named by a device table, or a problem message."""
    name = table.get("model")
    if not isinstance(name, str):
        what = "missing model name" if name is None else f"a model name is a string, got {name!r}"
        return None, [f"{where}, field 'model': {what} (one of {', '.join(MODELS[role])})"]
    cls = MODELS[role].get(name.upper())
    if cls is None:
        return None, [f"{where}, field 'model': unknown {role} model '{name}' "
                      f"(supported: {', '.join(MODELS[role])})"]
    return cls, []
