# Jupyter Book 1.x configuration of the chaos_naf book (built offline: `jupyter-book build -W .`).
title: "Model-free control of chaos with continuous deep Q-learning: an executable reproduction"
author: "The chaos_naf authors"
copyright: "2025"
logo: ""

# Only the pages listed in _toc.yml are read; everything below is never a page.
only_build_toc_files: true
exclude_patterns:
  - _build
  - .venv
  - .ci-venv
  - README.md
  - tests
  - benchmarks
  - runs
  - experiments
  - _ext
  - _static
  - book/_cache
  - .pytest_cache            # written by a pytest run without -p no:cacheprovider
  - "**/.pytest_cache"
  - "**.ipynb_checkpoints"
  - Thumbs.db
  - .DS_Store

# Every notebook is executed at every build; an error in any cell fails the build.
execute:
  execute_notebooks: force   # myst-nb nb_execution_mode
  timeout: 1800              # seconds per cell (nb_execution_timeout)
  allow_errors: false        # a raising cell stops the notebook (nb_execution_allow_errors)
  raise_on_error: true       # ...and fails the build instead of logging a warning (nb_execution_raise_on_error)
  show_tb: true              # print the traceback of a failing cell (nb_execution_show_tb)
  run_in_temp: false         # the notebook's folder (book/) is the working directory
  stderr_output: show

parse:
  myst_enable_extensions:
    - amsmath
    - colon_fence
    - dollarmath
    - substitution

bibtex_bibfiles:
  - references.bib           # loads sphinxcontrib.bibtex

# No launch buttons, repository links or comments: nothing that needs the network.
launch_buttons:
  notebook_interface: classic
  binderhub_url: ""
  jupyterhub_url: ""
  colab_url: ""
  deepnote_url: ""
  thebe: false
repository:
  url: ""
  path_to_book: ""
  branch: main
html:
  use_edit_page_button: false
  use_repository_button: false
  use_issues_button: false
  use_multitoc_numbering: true
  home_page_in_navbar: true
  comments:
    hypothesis: false
    utterances: false

sphinx:
  local_extensions:
    paper_equation_numbers: _ext
  extra_extensions:
    - sphinx-mathjax-offline   # MathJax 3 served from _static/mathjax, no CDN
    - sphinx_exercise
    - sphinx_togglebutton
    - sphinx_proof             # Algorithm 1 as a numbered, referable prf:algorithm
  config:
    nb_execution_raise_on_error: true   # same as execute.raise_on_error, set at the Sphinx level too
    nb_render_markdown_format: myst     # Markdown outputs of cells (the report's tables) are rendered as MyST
    nb_execution_show_tb: true
    bibtex_reference_style: author_year
    numfig: true
    math_numfig: false         # equation numbers are the labels' own (see the report on eq-N)
    html_show_copyright: false
    html_static_path: ["_static"]
    html_css_files: ["chaos_naf.css"]   # glued numbers in the text's own weight
    suppress_warnings: []
