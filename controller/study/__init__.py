"""Studies beyond one case: the shared executor (:mod:`.executor`), study files and their
case runners (:mod:`.spec`, :mod:`.cases`), ``shaketable sweep`` (:mod:`.sweep`) and robust
tuning (:mod:`.robust`)."""
