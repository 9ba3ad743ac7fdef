"""``capsviz inspect --serve DIR...``: run directories through Rerun's catalog server, every episode a
segment with its properties as columns, deep links to its drift and pivotal events, incomplete files flagged.

The server is a real ``capsviz inspect`` process; the test reads it back with Rerun's own catalog client."""

from __future__ import annotations

import json
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import rerun as rr

from capsviz.cli import main


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A recorded run of three episodes, the last cut short (no footer), and a worker's ``.partial`` left."""
    out = tmp_path_factory.mktemp("catalog") / "run"
    assert main(["record", "--task", "fork", "--method", "caps", "--gamma", "1.2", "--episodes", "3", "--out", str(out),
                 "--recorder", "loop", "--quiet"]) == 0  # fmt: skip
    cut = out / "episode_0002.rrd"
    data = cut.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    shutil.copy(out / "episode_0000.rrd", out / "episode_0003.rrd.0123456789ab.partial")
    return out


@pytest.mark.slow
def test_serve_lists_every_episode_as_a_segment_with_properties_links_and_flags(run_dir: Path, tmp_path: Path) -> None:
    port, summary = _free_port(), tmp_path / "catalog.json"
    proc = subprocess.Popen([sys.executable, "-m", "capsviz", "inspect", "--serve", str(run_dir), "--grpc-port", str(port),
                             "--json", str(summary)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 300
        while not summary.exists():
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, "no catalog summary"
            time.sleep(0.2)
        doc = json.loads(summary.read_text())
        assert doc["url"] == f"rerun+http://127.0.0.1:{port}"
        segments = {Path(s["file"]).name: s for s in doc["segments"]}
        assert set(segments) == {"episode_0000.rrd", "episode_0001.rrd", "episode_0002.rrd"}
        assert [segments[n]["complete"] for n in sorted(segments)] == [True, True, False]
        assert doc["partial_files"] == [str(run_dir / "episode_0003.rrd.0123456789ab.partial")]
        for name in ("episode_0000.rrd", "episode_0001.rrd"):
            s = segments[name]
            assert s["properties"]["task"] == "fork" and s["properties"]["method"] == "caps"
            assert isinstance(s["properties"]["success"], bool) and 0.0 <= s["properties"]["trigger_rate"] <= 1.0
            for link in s["events"]:
                assert f"segment_id={s['segment_id']}" in link["url"] and "time_selection=step@" in link["url"]
        assert any(s["events"] for s in segments.values()), "fork caps episodes have drift or failure events"
        # the server itself: the segment table has the properties as columns, one row per file
        client = rr.catalog.CatalogClient(doc["url"])
        table = client.get_dataset("run").segment_table().to_arrow_table()
        for column in ("property:capsviz:task", "property:capsviz:method", "property:capsviz:seed", "property:outcome:success",
                       "property:outcome:end_reason", "property:outcome:trigger_rate"):  # fmt: skip
            assert column in table.column_names
        assert sorted(table.column("rerun_segment_id").to_pylist()) == sorted(s["segment_id"] for s in segments.values())
        printed = proc.stdout.readline()
        assert printed.startswith(f"catalog: {doc['url']}")
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 0


@pytest.mark.slow
def test_serve_refuses_a_file_with_one_line(run_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["inspect", "--serve", str(run_dir / "episode_0000.rrd")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--serve serves run directories" in err[0]
