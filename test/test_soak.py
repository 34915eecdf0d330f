"""The soak benchmark, shortened: 30 s of 30 Hz 1280x720 through the live node with a prompt change and a
re-init; the node's RSS must stay flat after the first 10 s (10 % here, against the benchmark's 5 %: the
short run has fewer samples to average the allocator's noise over), no worker error may be reported, and the
detections must stay on the square."""
import json
import subprocess
import sys

from ros_helpers import REPO


def test_short_soak_keeps_memory_flat(tmp_path):
    out = tmp_path / "soak.json"
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "soak_node.py"), "--duration", "30",
                           "--prompt-every", "10", "--reinit-every", "20", "--report-every", "5",
                           "--baseline-after", "10", "--tolerance", "10", "--json", str(out),
                           "--log-dir", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert result["passed"] and result["processed"] > 30 and result["worker_errors"] == 0
    assert result["processed"] + result["dropped"] <= result["published"] + 1
    assert result["on_target"] >= 0.9, "the shipped weights follow the square through the prompt change and re-init"
    print(proc.stdout)
