"""What the recipes share around the kit: the comparison methods (`methods`) and the benchmarks' synthetic inputs and
timing (`bench`)."""
