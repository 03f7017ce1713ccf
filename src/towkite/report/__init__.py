"""The report layer: Table II (:mod:`.table2`), the figures (:mod:`.figures`) and the animation (:mod:`.animation`),
the pipeline's wall time (:mod:`.pipeline_bench`), and the PDF as data (:mod:`.data`, ``report.json``, its first
page from :mod:`.summary`) laid out by a typst template (:mod:`.document`, ``templates/report.typ``)."""
