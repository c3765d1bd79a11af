"""Reading results: the paper's figures (analyze), experts vs skills (alignment), the information measures
(mutual_information) and the chunks they score (skill_chunks). numpy and matplotlib; no model imports at the
top."""
