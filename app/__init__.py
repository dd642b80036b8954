"""The RLBMI workbench application: the paper's Section III analysis, the Rerun recording and the command line."""
