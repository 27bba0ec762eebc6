"""Seeing a set: a self-contained HTML report of sets and mixtures, and a Rerun recording of their frames in 3D.

The report (:func:`defm_data.report.build.build_report`, ``defm-data report``):

* :mod:`.gather` — the numbers, from manifests and Parquet indexes alone, in batches (:mod:`.quantiles`: exact
  quantiles in flat memory), and the seeded choice of samples;
* :mod:`.samples` — reading the chosen samples (whole for the grid, records only for the rest);
* :mod:`.grid` — the sample grid in one colour map with its colour bar in metres; :mod:`.inputs` — pictures of
  skipped inputs; :mod:`.charts` — SVG histograms; :mod:`.selection` and :mod:`.stats_file` — the optional
  curation selection and stats.json;
* :mod:`.page` and :mod:`.html` — the page itself, one file with nothing fetched from anywhere.

The recording (:mod:`.view`, ``defm-data view``): each source's frames as Rerun depth images under a pinhole camera.
"""
