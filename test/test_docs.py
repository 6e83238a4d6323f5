"""The README and docs/ as a reader meets them: every link and image resolves to a file in this
repository (none leaves it), every `.venv/bin/...` executable and `make` target they name exists,
and the interface table the README shows is the one in docs/interface.md."""
import glob
import os
import re

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOCS = ['README.md'] + sorted(os.path.relpath(p, ROOT)
                              for p in glob.glob(os.path.join(ROOT, 'docs', '*.md')))
# [text](target) and ![alt](target); the text may span lines, the target may not
LINK = re.compile(r'!?\[(?:[^\]\\]|\\.)*\]\(([^)\s]*)(?:\s+"[^"]*")?\)')
FENCE = re.compile(r'^```.*?^```', re.MULTILINE | re.DOTALL)


def read(name: str) -> str:
    with open(os.path.join(ROOT, name), encoding='utf-8') as stream:
        return stream.read()


def prose(text: str) -> str:
    """The text outside fenced code blocks and inline code (links there are not links)."""
    text = FENCE.sub('', text)
    return re.sub(r'`[^`\n]*`', '', text)


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r'[`*]', '', heading.strip().lower())
    text = re.sub(r'[^\w\- ]', '', text)
    return text.replace(' ', '-')


def anchors(name: str) -> set[str]:
    headings = re.findall(r'^#{1,6}\s+(.+?)\s*#*\s*$', FENCE.sub('', read(name)), re.MULTILINE)
    return {slug(h) for h in headings}


def links(name: str) -> list[str]:
    return LINK.findall(prose(read(name)))


def test_the_docs_exist_and_the_readme_links_each_of_them():
    assert len(DOCS) > 1, 'docs/*.md missing'
    readme_targets = {target.split('#')[0] for target in links('README.md')}
    for name in DOCS[1:]:
        assert name in readme_targets, f'README.md does not link {name}'


@pytest.mark.parametrize('name', DOCS)
def test_every_link_and_image_resolves_inside_the_repository(name):
    found = links(name)
    assert found, f'{name} has no links at all (is the pattern still right?)'
    problems = []
    for target in found:
        path, _, fragment = target.partition('#')
        if re.match(r'^[a-z][a-z0-9+.-]*:', target) or target.startswith('//'):
            problems.append(f'{target}: leaves the repository (a URL)')
            continue
        if path.startswith('/'):
            problems.append(f'{target}: an absolute path')
            continue
        resolved = os.path.normpath(os.path.join(ROOT, os.path.dirname(name), path))
        if os.path.commonpath([resolved, ROOT]) != ROOT:
            problems.append(f'{target}: leaves the repository')
            continue
        if not os.path.exists(resolved):
            problems.append(f'{target}: no such file')
            continue
        if fragment:
            document = os.path.relpath(resolved, ROOT) if path else name
            if not document.endswith('.md') or fragment not in anchors(document):
                problems.append(f'{target}: no heading #{fragment} in {document}')
    assert not problems, f'{name}:\n' + '\n'.join(problems)


@pytest.mark.parametrize('name', DOCS)
def test_nothing_points_outside_the_repository(name):
    text = read(name)
    for pattern in ('../shared', '/work/', 'file://'):
        assert pattern not in text, f'{name} mentions {pattern!r}, which a clone does not have'


def console_scripts() -> set[str]:
    return set(re.findall(r"'([\w-]+) = conveyor_ros[\w.]*:\w+'", read('setup.py')))


def test_every_venv_executable_named_is_installed_by_setup_py():
    # `.venv/bin/python` and the tools requirements.txt brings are the venv's own
    known = console_scripts() | {'python', 'activate', 'ruff', 'colcon', 'pytest'}
    for name in DOCS:
        for executable in re.findall(r'\.venv/bin/([\w-]+)', read(name)):
            assert executable in known, f'{name} names .venv/bin/{executable}, which nothing installs'


def test_every_make_target_named_exists():
    targets = set(re.findall(r'^([\w-]+):', read('Makefile'), re.MULTILINE))
    for name in DOCS:
        for target in re.findall(r'`make (\w[\w-]*)', read(name)):
            assert target in targets, f'{name} names `make {target}`, which the Makefile lacks'
        for block in FENCE.findall(read(name)):
            for target in re.findall(r'^make (\w[\w-]*)', block, re.MULTILINE):
                assert target in targets, f'{name} runs `make {target}`, which the Makefile lacks'


def interface_table(name: str) -> list[str]:
    text = read(name)
    marker = '<!-- interface table'
    assert text.count(marker) == 1, f'{name} should have one interface table marker'
    after = text.split(marker, 1)[1].split('\n', 1)[1]
    rows = []
    for line in after.splitlines():
        if not line.startswith('|'):
            break
        rows.append(line.strip())
    assert len(rows) > 2, f'{name}: no table after the interface table marker'
    return rows


def test_the_readme_shows_the_interface_table_of_docs_interface():
    assert interface_table('README.md') == interface_table('docs/interface.md')


def test_parameter_tables_share_one_format():
    """Every table under docs/interface.md's Parameters heading: name, default, unit, allowed,
    description; one row per parameter, no name twice in one table."""
    text = read('docs/interface.md')
    section = text.split('\n## Parameters', 1)[1].split('\n## ', 1)[0]
    tables = re.findall(r'^(\|.*\|\n)(\|[-| ]+\|\n)((?:\|.*\|\n)+)', section, re.MULTILINE)
    assert len(tables) >= 10, f'found only {len(tables)} parameter tables'
    for header, _, body in tables:
        assert header.strip() == '| name | default | unit | allowed | description |', header
        names = []
        for row in body.splitlines():
            cells = [c.strip() for c in row.strip().strip('|').split(' | ')]
            assert len(cells) == 5, f'a row without five cells: {row}'
            assert re.fullmatch(r'`[\w.]+`', cells[0]), f'name not a `name`: {row}'
            assert cells[1].startswith('`') and cells[1].endswith('`'), f'default not code: {row}'
            assert cells[3] and cells[4], f'allowed or description empty: {row}'
            names.append(cells[0])
        assert len(names) == len(set(names)), f'a name twice in one table: {names}'
