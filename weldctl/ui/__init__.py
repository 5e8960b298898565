"""The operator's web screen: `weldctl ui`, a process beside the daemon that talks to it only through its socket."""
