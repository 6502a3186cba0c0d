"""The stages of the pipeline; each module builds one thing (DESIGN.md section 2)."""
