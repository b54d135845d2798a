# mypy reads CasADi through this stub, as Any: CasADi 3.8's generated stubs reject valid calls (its DM/MX/SX
# arithmetic, vertcat of lists, FunctionBuffer's set_arg) and would need casts wherever the MPC builds a graph.
from typing import Any

def __getattr__(name: str) -> Any: ...
