"""MAVLink 2 wire: the ``trms.xml`` dialect, its generated module and the codec."""

from pathlib import Path

#: The dialect XML (includes the pinned common.xml beside it).
DIALECT_XML = Path(__file__).with_name("trms.xml")
#: The committed generated Python module.
GENERATED_PY = Path(__file__).parent / "generated" / "trms.py"
