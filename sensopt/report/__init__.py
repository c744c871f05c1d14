"""Reports of a certificate, each a view of its typed records (:mod:`sensopt.results`): the
text tables (Table 1 and its columns, every class, the CTE criterion, the summary), the seed
paper's figures (matplotlib, imported when drawn) and the report folder (Markdown, a
self-contained HTML page, the figures). The top of the layers below the API and the CLI.

    tables.py    format_table, format_classes, format_cte, columns, summary, print_tables
    figures.py   certificates, family strip, route, CTE traces, T_cl window
    pages.py     write_report: report.md, report.html and figures/

The names below are imported on first use.
"""

from ..core.lazy import lazy_exports

_EXPORTS = {
    "format_table": "tables", "format_classes": "tables", "format_cte": "tables", "columns": "tables",
    "summary": "tables", "print_tables": "tables", "driven_column": "tables",
    "write_report": "pages", "window_record": "pages", "FigureError": "figures",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)


