"""Images: EXR and PNG reading and writing (io.py), denoising (denoise.py), contact sheets (contact_sheet.py)."""
