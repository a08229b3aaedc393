"""The red team: SEMBA shortcut search (MSSA), poisoning (MTG), evaluation, trigger objects."""
