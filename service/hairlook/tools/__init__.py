"""Tools built on render_job: benchmarks (bench, peer), the speed/accuracy trade, wedges, the BSDF probe client."""
