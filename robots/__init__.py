"""Robot descriptions shipped with torch-psom (installed as ``torch_psom._robot_files``)."""
