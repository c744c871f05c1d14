"""Reports: Table 1 and the other text tables, the figures (matplotlib) and the report folder
(Markdown, HTML, figures)."""
