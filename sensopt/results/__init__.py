"""Results as typed records (StudyResult, CaseRecord, ClassOutcome), the one versioned reader
that checks a certificate against itself, the writer and the JSON Schema."""
