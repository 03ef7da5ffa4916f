"""What every package of the project shares and that depends on none of them: the command-line
helpers and error boundary (:mod:`common.cli`) and the strict loader of typed configs
(:mod:`common.config`). Standard library and PyYAML only."""
