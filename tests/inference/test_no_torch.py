"""The on-vehicle runtime must not pull in torch (the TX2 has none)."""
import subprocess
import sys


def test_importing_vehicle_packages_does_not_import_torch():
    code = ("import sys, firmware_bridge, inference, inference.cli, inference.config, inference.metadata, deploy, "
            "inference.camera, inference.policy, inference.preprocess, inference.postprocess, inference.drive, "
            "inference.recording, deploy.preflight; "
            "bad = [m for m in ('torch', 'models', 'finetune', 'sitl') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_drive_help_does_not_import_torch():
    code = ("import sys; from branchpilot.drive import main\n"
            "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "sys.exit(1 if [m for m in ('torch', 'sitl', 'finetune', 'models') if m in sys.modules] else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "usage: drive" in r.stdout
