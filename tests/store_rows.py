"""Reading a results store the way a test inspects it: every episode row, or none yet."""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import Any


def episode_rows(db: Path) -> list[dict[str, Any]]:
    """All episode rows ordered by (task, trial); [] before the file or its tables exist."""
    if not db.exists():
        return []
    conn = sqlite3.connect(str(db), timeout=30)
    conn.row_factory = sqlite3.Row
    try:
        return [dict(r) for r in conn.execute("SELECT * FROM episodes ORDER BY task_id, trial")]
    except sqlite3.OperationalError:
        return []  # the tables are not created yet
    finally:
        conn.close()
