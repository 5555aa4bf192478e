"""tofeval's benchmarks: ``python -m benchmarks`` (``make bench``) from the repository root.

One module per benchmark (``bench_*.py``), each timing the fast path and checking its output
against a plain reference implementation on the same input in the same run. See README.md.

(The ``dash`` distribution, which open3d pulls in, also installs a top-level ``benchmarks``
package; run from the repository root so that this one is found first.)
"""
