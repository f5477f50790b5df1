"""The packaged Hydra configs (a package so that Hydra finds them inside an installed kcbf)."""
