"""``espada studio``: see, correct and seed the labels in a browser, then propagate from the page.

A local web app on 127.0.0.1 (Starlette under uvicorn, plain HTML/CSS/JS assets shipped in this
package, no build step and no network at run time), behind a random access token as Jupyter's:

* :mod:`flows.studio.sources` — where the dataset, a person's labels and the pipeline's outputs live,
  and loading every label table the pages show (seed, propagated, ground truth, a person's);
* :mod:`flows.studio.labels` — saving a person's labels (the seed labels table, additional seeds,
  reviewed episodes) atomically with a manifest;
* :mod:`flows.studio.coverage` — the length-normalised alignment cost of every episode to its best
  seed, and the next seed to label;
* :mod:`flows.studio.frames` — camera frames as JPEGs, decoded once per episode with PyAV;
* :mod:`flows.studio.keyframes` — tracking keyframes (boxes) written to the ``tracks.keyframes`` file;
* :mod:`flows.studio.propagate` — the one call into the propagate Prefect flow;
* :mod:`flows.studio.model` — what the pages show and change (label tables, episodes, keyframes, costs);
* :mod:`flows.studio.jobs` — the job queue (propagate, coverage) with progress;
* :mod:`flows.studio.bodies` — the request bodies: strict, bounded pydantic models;
* :mod:`flows.studio.app` — the HTTP side: routes, the token, Origin and error statuses;
* :mod:`flows.studio.server` — binding 127.0.0.1 and serving the app with uvicorn;
* :mod:`flows.studio.command` — the ``espada studio`` command body.

    espada studio --dataset ~/datasets/g1_pick_bottle [--labels DIR] [--port 8765]
"""
