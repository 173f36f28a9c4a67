import subprocess
import sys


def test_cli_reports_version():
    out = subprocess.run([sys.executable, "-m", "softrom.pipeline.cli", "--version"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "softrom, version" in out.stdout
