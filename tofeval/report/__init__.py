"""Reports: documents built from a study's tables and figures, rendered to Markdown and HTML.

``document`` holds the report model (sections, text, table and figure references) and its
renderers; ``compare`` builds the compare and diagnose reports; ``cloud_views`` renders point
clouds to images (Open3D off-screen, or a projection fallback). Computation stays in the
packages that own it: a report only formats figures it is given. May import the root modules
and ``tofeval.fit`` (the comparison's types).
"""
