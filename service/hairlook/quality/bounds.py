"""What a job's render may cost, bounded before it is queued: its pixel samples and an estimate of its memory.

A job at 1024² with ``spp: 1048576`` asks for 1.1e12 samples and would hold a worker for days; one at 16384²
needs tens of gigabytes for its image and AOV buffers alone. The service refuses both at submission (422 naming
the field and the limit: Settings.max_samples, Settings.max_render_bytes), before a worker ever sees them; the
time limit of every attempt (Settings.default_time_limit_s) bounds what gets through.

The memory estimate is the image's: ``pixels x channels x BYTES_PER_CHANNEL_PIXEL`` on top of the renderer's base.
The constant is measured (peak RSS of `hairlook render`, renderer and service side together, at 1024² and 2048²,
1 spp, lavapipe, this repository's demo groom): 12.9 B per channel and pixel, the beauty's RGBA and each AOV's
channels counted, for the accumulation buffers, the read-back image, the EXR written and the preview made from it.
Geometry is bounded separately by the input budget (hairlook.schema.limits.Budget).
"""

from __future__ import annotations

from dataclasses import dataclass

from hairlook.schema.job import Job

BYTES_PER_CHANNEL_PIXEL = 13
BASE_BYTES = 400 << 20          # the renderer and service processes before any image (measured: ~340 MB)
BEAUTY_CHANNELS = 4
AOV_CHANNELS = {"albedo": 3, "specular_albedo": 3, "N": 3, "roughness": 1, "Z": 1, "hair.primitive_id": 1,
                "hair.model_id": 1, "sample_count": 1, "normal_mean": 3}
DENOISED_CHANNELS = 3


@dataclass(frozen=True)
class RenderCost:
    samples: int        # width x height x render.spp (the cap: adaptive sampling and target_error may stop sooner)
    channels: int       # image channels written (beauty, AOVs, denoised)
    bytes: int          # the estimated peak memory of the render


def render_cost(job: Job) -> RenderCost:
    r = job.render
    pixels = r.width * r.height
    channels = BEAUTY_CHANNELS + sum(AOV_CHANNELS[a] for a in r.aovs) + (DENOISED_CHANNELS if r.denoise else 0)
    return RenderCost(samples=pixels * r.spp, channels=channels,
                      bytes=BASE_BYTES + pixels * channels * BYTES_PER_CHANNEL_PIXEL)


def _size(n: int) -> str:
    return f"{n / (1 << 30):.1f} GiB" if n >= 1 << 30 else f"{n / (1 << 20):.0f} MiB"


def cost_errors(job: Job, *, max_samples: int, max_bytes: int) -> list[str]:
    """One line per bound the job's render is over (empty: it fits), naming the fields, the value and the limit."""
    r = job.render
    cost = render_cost(job)
    errors = []
    if cost.samples > max_samples:
        errors.append(f"render.spp: {r.width} x {r.height} pixels x {r.spp} spp = {cost.samples:.3g} samples, more "
                      f"than the service's limit of {max_samples:.3g} (max_samples); lower render.spp or the "
                      "resolution, or give render.adaptive / render.target_error with a lower cap")
    if cost.bytes > max_bytes:
        errors.append(f"render.width: {r.width} x {r.height} pixels with {cost.channels} image channels need about "
                      f"{_size(cost.bytes)}, more than the service's limit of {_size(max_bytes)} "
                      "(max_render_bytes); lower the resolution or ask for fewer render.aovs")
    return errors
