"""Workers: claim jobs from the store and render them through hairlook.renderer.render_job."""
