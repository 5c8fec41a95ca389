"""The CPU flag is in XLA_FLAGS after importing srsa_jax (jaxlib 0.10), and user flags are kept."""

import os
import subprocess
import sys

from srsa_jax import _xla_flags


def _flags_after_import(env_flags: str | None) -> str:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    if env_flags is not None:
        env["XLA_FLAGS"] = env_flags
    code = "import os, srsa_jax; print(os.environ.get('XLA_FLAGS', ''))"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_flag_added_only_where_jaxlib_has_it():
    flags = _flags_after_import(None)
    if _xla_flags.jaxlib_needs_fusion_flag():
        assert (
            flags == "--xla_cpu_use_fusion_emitters=false --xla_cpu_experimental_ynn_fusion_type="
        )
    else:
        assert "--xla_cpu_use_fusion_emitters" not in flags and "ynn" not in flags


def test_user_flags_are_kept_and_not_overridden():
    user = (
        "--xla_force_host_platform_device_count=2 --xla_cpu_use_fusion_emitters=true "
        "--xla_cpu_experimental_ynn_fusion_type=default"
    )
    assert _flags_after_import(user) == user
    other = "--xla_force_host_platform_device_count=2"
    flags = _flags_after_import(other)
    assert flags.startswith(other)
    assert ("--xla_cpu_use_fusion_emitters=false" in flags) == _xla_flags.jaxlib_needs_fusion_flag()


def test_version_rule(monkeypatch):
    for version, expected in [
        ("0.10.2", True),
        ("0.11.2", False),
        ("0.12.0.1", False),
        ("0.4.30", True),
    ]:
        monkeypatch.setattr(_xla_flags.metadata, "version", lambda _name, v=version: v)
        assert _xla_flags.jaxlib_needs_fusion_flag() is expected
