"""Renders under the Khronos validation layer (Debian's vulkan-validationlayers) with synchronization validation:
any error or warning the layer reports fails the test. The layer is part of the set-up (scripts/setup_system.sh),
so a missing layer is a failure too, not a skip.

With this layer version (1.3.239) sync validation does not track ray-tracing dispatches or acceleration-structure
builds; the barriers around those are checked by reading renderer.cpp / accel.cpp, not here."""

from __future__ import annotations

from pathlib import Path

import pytest

from support import hairpt_env, prepare_scene, run_hairpt, write_job_file

LAYER_MANIFEST = Path("/usr/share/vulkan/explicit_layer.d/VkLayer_khronos_validation.json")
ACTIVE = "Khronos Validation Layer Active"
SYNC = "VK_VALIDATION_FEATURE_ENABLE_SYNCHRONIZATION_VALIDATION"


def validation_env(tmp_path: Path) -> tuple[dict, Path]:
    """(environment, log file): the layer on, sync validation on, every message class logged to a file
    (without a settings file this layer version reports nothing; without log_filename it writes to stdout)."""
    log = tmp_path / "validation.log"
    settings = tmp_path / "vk_layer_settings.txt"
    settings.write_text("khronos_validation.report_flags = error,warn,perf,info\n"
                        f"khronos_validation.log_filename = {log}\n")
    return hairpt_env(VK_INSTANCE_LAYERS="VK_LAYER_KHRONOS_validation",
                      VK_LAYER_ENABLES=f"{SYNC}_EXT:VALIDATION_CHECK_ENABLE_SYNCHRONIZATION_VALIDATION_QUEUE_SUBMIT",
                      VK_LAYER_SETTINGS_PATH=str(settings)), log


def problems(log: Path) -> list[str]:
    """The layer's error / warning / performance messages (its INFO status lines are not problems)."""
    text = log.read_text(errors="replace")
    assert ACTIVE in text and SYNC in text, f"the layer did not run with sync validation:\n{text[:2000]}"
    return [line for line in text.splitlines()
            if "(ERROR" in line or "(WARN" in line or "(PERF" in line or "SYNC-HAZARD" in line]


@pytest.mark.parametrize("mode,bounds", [("lss_emulated", True), ("dots", False)])
def test_render_is_clean_under_validation(tmp_path, mode, bounds):
    assert LAYER_MANIFEST.is_file(), "vulkan-validationlayers is not installed (scripts/setup_system.sh installs it)"
    job = write_job_file(tmp_path, geometry={"mode": mode},
                         render={"width": 24, "height": 16, "spp": 2, "spp_per_batch": 1,
                                 "hair_primary_bounds": bounds, "aovs": ["albedo", "N", "Z", "hair.primitive_id"]})
    env, log = validation_env(tmp_path)
    run_hairpt("render", prepare_scene(job, tmp_path), "--out", tmp_path / "o", env=env, check=True, timeout=600)
    assert (tmp_path / "o" / "render.exr").is_file()
    found = problems(log)
    assert not found, "validation layer messages:\n" + "\n".join(found[:20])
