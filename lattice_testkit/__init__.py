"""The product's public test kit: what the tests, the benchmarks and the golden-vector writers
share, shipped so that anyone extending lattice-session can test against the same fixtures.

- :mod:`lattice_testkit.shapes`: the named shape zoo (closed and open meshes by topology class);
- :mod:`lattice_testkit.doo_sabin`: a reference Doo-Sabin subdivision written independently of
  :mod:`lattice_core.rounding`;
- :mod:`lattice_testkit.synthetic`: seeded synthetic sessions through the real server code;
- :mod:`lattice_testkit.web`: the browser (Chromium) settings and a static file server;
- :mod:`lattice_testkit.scene_screenshots`: the demo scenes' screenshots in docs/scenes.md.

Nothing in lattice_core, session, clients or replay imports it (tests/test_layering.py).
"""
