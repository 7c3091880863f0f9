"""Bundled case files (plain JSON, format cvfit.case/1): copy one and edit it."""
