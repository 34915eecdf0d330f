"""``mambatrack-demo``: a synthetic night flight played live to the node (`demo`), the contact sheet and video
of a run (`contact_sheet`), and the child process with its output in a log file that runs the node (`child`).
"""
