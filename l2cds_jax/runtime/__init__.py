"""The process and its devices: the device mesh and placing arrays on it, joining the hosts of a
multi-process run, probing the backend the environment asks for, the compilation cache, and
refusing requests the machine cannot hold."""
