"""The official UniAD checkpoint's tensor names and shapes (``uniad_base_e2e_state_dict.tsv``)."""
