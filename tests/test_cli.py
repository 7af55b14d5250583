import subprocess
import sys



def test_help_lists_available_verbs():
    out = subprocess.run([sys.executable, "-m", "gpfactors", "--help"], capture_output=True, text=True, check=True)
    assert "usage: gpfactors" in out.stdout


def test_unknown_verb_is_rejected():
    out = subprocess.run([sys.executable, "-m", "gpfactors", "no-such-verb"], capture_output=True, text=True)
    assert out.returncode != 0
    assert "invalid choice" in out.stderr
